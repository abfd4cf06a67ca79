"""Shared fixtures: small scenes written in the layouts the trainer reads, with exact
ground truth (a textured plane, so depth is known in closed form at every pixel)."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Plane n·X = k in world coordinates (view 0's camera frame): tilted about both axes.
PLANE_N = np.array([0.25, -0.15, 1.0])
PLANE_K = 5.0


def plane_depth(K, R, t, h, w):
    """Camera-frame z of the plane at every pixel centre (§0 convention)."""
    c = -R.T @ t
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    d = cam @ R  # R^T cam, world direction whose camera z is 1
    return (PLANE_K - PLANE_N @ c) / (d @ PLANE_N)


def texture(P):
    x, y = P[..., 0], P[..., 1]
    r = 0.5 + 0.25 * np.sin(7.1 * x) * np.cos(5.3 * y) + 0.2 * np.sin(23.0 * x + 11.0 * y)
    g = 0.5 + 0.3 * np.cos(9.7 * y - 3.1 * x)
    b = 0.5 + 0.3 * np.sin(13.0 * (x + y)) * np.sin(4.0 * x)
    return np.clip(np.stack([r, g, b], -1), 0, 1)


def render(K, R, t, h, w):
    z = plane_depth(K, R, t, h, w)
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], -1)
    P = (cam - t) @ R  # R^T (x - t)
    return (texture(P) * 255).round().astype(np.uint8), z.astype(np.float32)


def rotation(ax, ay):
    cx, sx, cy, sy = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return rx @ ry


def rig(views):
    """World-to-camera poses: view 0 at the origin, the others around it."""
    poses = [(np.eye(3), np.zeros(3))]
    for i in range(1, views):
        a = 2 * np.pi * i / views
        c = np.array([0.35 * np.cos(a), 0.25 * np.sin(a), 0.05 * i])
        R = rotation(0.02 * i, -0.04 * np.cos(a))
        poses.append((R, -R @ c))
    return poses


def matrix_to_quaternion(R):
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                     (R[1, 0] - R[0, 1]) / (4 * w)])


def write_scene(root, views=3, h=56, w=84, invalid_corner=True):
    """Our layout (crates/scene write_scene): images/, gt/, sparse/ text model."""
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    os.makedirs(os.path.join(root, "gt"), exist_ok=True)
    os.makedirs(os.path.join(root, "sparse"), exist_ok=True)
    K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    lines = []
    for i, (R, t) in enumerate(rig(views)):
        rgb, z = render(K, R, t, h, w)
        if invalid_corner:
            z[:3, :4] = 0.0  # "no surface": takes part in no loss term
        Image.fromarray(rgb).save(os.path.join(root, "images", f"view_{i:03d}.png"))
        np.save(os.path.join(root, "gt", f"view_{i:03d}.npy"), z)
        q = matrix_to_quaternion(R)
        lines.append(f"{i + 1} {float(q[0])!r} {float(q[1])!r} {float(q[2])!r} {float(q[3])!r} {float(t[0])!r} {float(t[1])!r} {float(t[2])!r} 1 view_{i:03d}.png")
        lines.append("")
    with open(os.path.join(root, "sparse", "cameras.txt"), "w") as f:
        f.write(f"# Camera list\n1 PINHOLE {w} {h} {float(K[0, 0])!r} {float(K[1, 1])!r} {float(K[0, 2])!r} {float(K[1, 2])!r}\n")
    with open(os.path.join(root, "sparse", "images.txt"), "w") as f:
        f.write("# Image list\n" + "\n".join(lines) + "\n")
    with open(os.path.join(root, "sparse", "points3D.txt"), "w") as f:
        f.write("# 3D point list\n")
    return K, rig(views)


@pytest.fixture
def scene_root(tmp_path):
    """Two scenes of 3 views at 56 x 84 under one root."""
    root = tmp_path / "scenes"
    for s in range(2):
        write_scene(str(root / f"scene_{s:03d}"))
    return str(root)
