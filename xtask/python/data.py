"""Training data: multi-view samples with cameras and ground-truth depth.

A sample is V views of one scene, view 0 first (the anchor MODEL.md §0 rebases on):
images [V,3,H,W] RGB in [0,1] (float32), K/R [V,3,3] and t [V,3] world-to-camera in the
§0 continuous pixel convention (float64), depth [V,H,W] camera-frame z (float32, 0 where
there is no ground truth). Every sample is brought to the training size H x W by scaling
to cover it (aspect kept) and cropping the centre, with K moved accordingly (§0:
fx' = s·fx, cx' = s·cx − crop); depth is resampled by nearest neighbour at the new pixel
centres (interpolating depth across an edge would invent surfaces).

Layouts:
- `scenes`: what the project's scene writer produces (crates/scene/src/colmap.rs
  `write_scene`, and `cargo xtask training-scenes`, one such folder per scene):
  `images/*.png`, `gt/<stem>.npy` (f32 [H,W]), `sparse/{cameras,images}.txt` (COLMAP text,
  PINHOLE or SIMPLE_PINHOLE), optionally a per-scene `*.json` (kept as metadata). A
  root folder holding several scene folders is read as all of them. One sample per scene
  and anchor view: the anchor and its V−1 nearest other views by camera centre.
- `blendedmvs`: BlendedMVS low-res (`<scan>/cams/XXXXXXXX_cam.txt` MVSNet cameras,
  `<scan>/cams/pair.txt`, `<scan>/blended_images/XXXXXXXX.jpg`,
  `<scan>/rendered_depth_maps/XXXXXXXX.pfm`). One sample per scan and reference view: the
  reference and the first V−1 source views of pair.txt. MVSNet cameras put pixel centres
  at integer coordinates, so the principal point moves by +0.5 into §0's convention.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np
import torch
from PIL import Image


@dataclass
class View:
    image: str  # path
    K: np.ndarray  # 3x3, §0 continuous convention, at the file's size
    R: np.ndarray  # 3x3 world-to-camera
    t: np.ndarray  # 3
    depth: str  # path (.npy or .pfm)
    size: tuple  # (H, W) of the files


@dataclass
class Sample:
    images: torch.Tensor
    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    depth: torch.Tensor
    name: str


@dataclass
class SampleSpec:
    """Which views of which scene make one sample."""
    scene: str
    views: list = field(default_factory=list)  # View objects, anchor first


class DataError(ValueError):
    pass


# ----------------------------------------------------------------------------------------
# File formats
# ----------------------------------------------------------------------------------------


def quaternion_to_matrix(qw, qx, qy, qz):
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    w, x, y, z = qw / n, qx / n, qy / n, qz / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_colmap_text(sparse: str):
    """COLMAP text model -> [(name, K, R, t, (H, W))] in images.txt order."""
    cams = {}
    path = os.path.join(sparse, "cameras.txt")
    with open(path) as f:
        for line in f:
            if not line.strip() or line.startswith("#"):
                continue
            parts = line.split()
            cid, model, w, h = parts[0], parts[1], int(parts[2]), int(parts[3])
            p = [float(v) for v in parts[4:]]
            if model == "PINHOLE":
                fx, fy, cx, cy = p[:4]
            elif model == "SIMPLE_PINHOLE":
                fx, cx, cy = p[:3]
                fy = fx
            else:
                raise DataError(f"{path}: camera {cid} is {model}; only PINHOLE and "
                                "SIMPLE_PINHOLE are read (undistort first)")
            cams[cid] = (np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), (h, w))
    path = os.path.join(sparse, "images.txt")
    with open(path) as f:
        lines = [ln.rstrip("\n") for ln in f if not ln.startswith("#")]
    views = []
    for i in range(0, len(lines), 2):
        parts = lines[i].split()
        if not parts:
            continue
        qw, qx, qy, qz, tx, ty, tz = (float(v) for v in parts[1:8])
        cid, name = parts[8], " ".join(parts[9:])
        if cid not in cams:
            raise DataError(f"{path}: image {name} uses camera {cid}, absent from cameras.txt")
        K, size = cams[cid]
        views.append((name, K, quaternion_to_matrix(qw, qx, qy, qz), np.array([tx, ty, tz]), size))
    return views


def read_pfm(path: str) -> np.ndarray:
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise DataError(f"{path}: not a PFM file")
        dims = re.findall(rb"\d+", f.readline())
        w, h = int(dims[0]), int(dims[1])
        scale = float(f.readline().strip())
        channels = 3 if kind == b"PF" else 1
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    if data.size != w * h * channels:
        raise DataError(f"{path}: {data.size} values for {w}x{h}x{channels}")
    data = data.reshape(h, w, channels)[::-1]  # PFM stores the bottom row first
    return np.ascontiguousarray(data[..., 0] if channels == 1 else data).astype(np.float32)


def write_pfm(path: str, depth: np.ndarray):
    h, w = depth.shape
    with open(path, "wb") as f:
        f.write(b"Pf\n%d %d\n-1.0\n" % (w, h))
        f.write(np.ascontiguousarray(depth[::-1], dtype="<f4").tobytes())


def read_mvsnet_cam(path: str):
    """MVSNet/BlendedMVS cam.txt -> (K in §0's convention, R, t)."""
    with open(path) as f:
        words = f.read().split()
    try:
        e = words.index("extrinsic")
        i = words.index("intrinsic")
        E = np.array([float(v) for v in words[e + 1:e + 17]]).reshape(4, 4)
        K = np.array([float(v) for v in words[i + 1:i + 10]]).reshape(3, 3)
    except (ValueError, IndexError) as err:
        raise DataError(f"{path}: not an MVSNet camera file ({err})") from None
    K = K.copy()
    K[0, 2] += 0.5  # pixel centres at integers -> at +0.5 (MODEL.md §0)
    K[1, 2] += 0.5
    return K, E[:3, :3], E[:3, 3]


def read_pairs(path: str):
    """pair.txt -> {ref: [src, ...]} in file order (best first)."""
    with open(path) as f:
        words = f.read().split()
    n = int(words[0])
    pairs, at = {}, 1
    for _ in range(n):
        ref, count = int(words[at]), int(words[at + 1])
        pairs[ref] = [int(words[at + 2 + 2 * k]) for k in range(count)]
        at += 2 + 2 * count
    return pairs


# ----------------------------------------------------------------------------------------
# Layouts -> sample specs
# ----------------------------------------------------------------------------------------


def is_scene_dir(path: str) -> bool:
    return os.path.isfile(os.path.join(path, "sparse", "images.txt"))


def scene_folder_specs(root: str, views: int):
    dirs = [root] if is_scene_dir(root) else sorted(
        os.path.join(root, d) for d in os.listdir(root) if is_scene_dir(os.path.join(root, d)))
    if not dirs:
        raise DataError(f"{root}: no scene folder (sparse/images.txt) here or one level down")
    specs = []
    for d in dirs:
        vs = []
        for name, K, R, t, size in read_colmap_text(os.path.join(d, "sparse")):
            stem = os.path.splitext(name)[0]
            vs.append(View(os.path.join(d, "images", name), K, R, t,
                           os.path.join(d, "gt", f"{stem}.npy"), size))
        if len(vs) < views:
            raise DataError(f"{d}: {len(vs)} views, fewer than --views {views}")
        centres = np.stack([-v.R.T @ v.t for v in vs])
        for a in range(len(vs)):
            dist = np.linalg.norm(centres - centres[a], axis=1)
            others = [j for j in np.argsort(dist, kind="stable") if j != a][: views - 1]
            specs.append(SampleSpec(f"{os.path.basename(d)}#{a}", [vs[a]] + [vs[j] for j in others]))
    return specs


def blendedmvs_specs(root: str, views: int):
    scans = sorted(d for d in os.listdir(root) if os.path.isfile(os.path.join(root, d, "cams", "pair.txt")))
    if not scans:
        raise DataError(f"{root}: no BlendedMVS scan (<scan>/cams/pair.txt)")
    specs = []
    for scan in scans:
        base = os.path.join(root, scan)
        pairs = read_pairs(os.path.join(base, "cams", "pair.txt"))

        def view(i):
            K, R, t = read_mvsnet_cam(os.path.join(base, "cams", f"{i:08d}_cam.txt"))
            img = os.path.join(base, "blended_images", f"{i:08d}.jpg")
            with Image.open(img) as im:
                w, h = im.size
            return View(img, K, R, t, os.path.join(base, "rendered_depth_maps", f"{i:08d}.pfm"), (h, w))

        for ref in sorted(pairs):
            src = pairs[ref][: views - 1]
            if len(src) < views - 1:
                continue
            specs.append(SampleSpec(f"{scan}#{ref}", [view(ref)] + [view(s) for s in src]))
    return specs


LAYOUTS = {"scenes": scene_folder_specs, "blendedmvs": blendedmvs_specs}


def parse_source(text: str):
    """`LAYOUT:DIR` (or a bare DIR, read as `scenes`)."""
    kind, sep, path = text.partition(":")
    if not sep or kind not in LAYOUTS:
        return "scenes", text
    return kind, path


# ----------------------------------------------------------------------------------------
# Loading at the training size
# ----------------------------------------------------------------------------------------


def cover_crop(size_in, size_out):
    """Scale s (to cover) and the crop offsets (x0, y0) in scaled pixels."""
    (h0, w0), (h, w) = size_in, size_out
    s = max(h / h0, w / w0)
    return s, (w0 * s - w) / 2.0, (h0 * s - h) / 2.0


def load_view(v: View, size):
    h, w = size
    s, x0, y0 = cover_crop(v.size, size)
    with Image.open(v.image) as im:
        im = im.convert("RGB")
        if im.size != (v.size[1], v.size[0]):
            raise DataError(f"{v.image}: {im.size[0]}x{im.size[1]}, its camera says {v.size[1]}x{v.size[0]}")
        if (h, w) != v.size:
            # box = the source region the output covers, so the crop is exact in subpixels
            box = (x0 / s, y0 / s, (x0 + w) / s, (y0 + h) / s)
            im = im.resize((w, h), Image.Resampling.BILINEAR, box=box, reducing_gap=None)
        rgb = torch.from_numpy(np.asarray(im, dtype=np.float32) / 255.0).permute(2, 0, 1)
    depth = np.load(v.depth) if v.depth.endswith(".npy") else read_pfm(v.depth)
    if depth.shape != tuple(v.size):
        raise DataError(f"{v.depth}: shape {depth.shape}, its camera is {v.size[1]}x{v.size[0]}")
    if (h, w) != v.size:
        xs = np.floor(((np.arange(w) + 0.5) + x0) / s).astype(np.int64).clip(0, v.size[1] - 1)
        ys = np.floor(((np.arange(h) + 0.5) + y0) / s).astype(np.int64).clip(0, v.size[0] - 1)
        depth = depth[ys[:, None], xs[None, :]]
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    K = v.K.copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = K[0, 2] * s - x0
    K[1, 2] = K[1, 2] * s - y0
    return rgb, K, torch.from_numpy(depth)


class MultiViewDataset:
    """Every sample of the given sources, in a fixed order."""

    def __init__(self, sources, views: int, size):
        self.views, self.size = views, tuple(size)
        self.specs = []
        for text in sources:
            kind, path = parse_source(text)
            if not os.path.isdir(path):
                raise DataError(f"{path}: not a folder")
            self.specs.extend(LAYOUTS[kind](path, views))

    def __len__(self):
        return len(self.specs)

    def __getitem__(self, i) -> Sample:
        spec = self.specs[i]
        imgs, Ks, depths = [], [], []
        for v in spec.views:
            rgb, K, d = load_view(v, self.size)
            imgs.append(rgb)
            Ks.append(K)
            depths.append(d)
        f64 = lambda a: torch.from_numpy(np.stack(a)).to(torch.float64)  # noqa: E731
        return Sample(torch.stack(imgs), f64(Ks), f64([v.R for v in spec.views]),
                      f64([v.t for v in spec.views]), torch.stack(depths), spec.scene)


def scene_metadata(scene_dir: str) -> dict:
    """The per-scene JSON files of a scene folder, by file name."""
    out = {}
    for name in sorted(os.listdir(scene_dir)):
        if name.endswith(".json"):
            with open(os.path.join(scene_dir, name)) as f:
                out[name] = json.load(f)
    return out
