#!/usr/bin/env python3
"""Run weights on scenes with the PyTorch model and write the depth maps for scoring.

    python3 xtask/python/evaluate.py --weights FILE --scenes DIR --out PRED_DIR
    cargo xtask eval-table --scenes DIR --weights FILE --pred "(d) no ray map=PRED_DIR"

For each scene folder of DIR (write_scene's layout, all views one sample, view 0 first, at
the scene's own size), writes PRED_DIR/<scene>/<stem>.npy (f32 [H, W] depth). The forward
leaves out the prior the file's `training.ablation` names (s2smvs_torch.ABLATIONS): such
weights are only meaningful with the forward they were trained with, which the engine
does not have. Scores come from `cargo xtask eval-table`, the engine's own §7 metrics.

    python3 xtask/python/evaluate.py --sparse-agreement COLMAP_SPARSE --pred RUN_OUT

prints, per view and overall, how many sparse-point observations of a COLMAP binary model
a reconstruction's depth/<stem>.npy matches within 5% (the real-photo check of
crates/s2smvs/tests/tool.rs).
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import s2smvs_torch as s2s  # noqa: E402
from data import read_colmap_text  # noqa: E402


def load_weights(path):
    from safetensors import safe_open
    with safe_open(path, "pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    cfg = json.loads(meta["config"])
    training = json.loads(meta.get("training", "{}"))
    model = s2s.S2SMVS({k: cfg[k] for k in s2s.CONFIG_KEYS})
    missing, unexpected = model.load_state_dict(
        {k.replace("pretrained.", "encoder.", 1) if k.startswith("pretrained.") else k: v.float()
         for k, v in tensors.items()}, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise SystemExit(f"{path}: missing {missing[:3]} unexpected {unexpected[:3]}")
    return model.eval(), training


def predict_scenes(weights, scenes, out, sampler):
    from PIL import Image
    model, training = load_weights(weights)
    ablation = training.get("ablation", "none")
    dirs = sorted(d for d in os.listdir(scenes) if os.path.isdir(os.path.join(scenes, d, "sparse")))
    for name in dirs:
        d = os.path.join(scenes, name)
        views = read_colmap_text(os.path.join(d, "sparse"))
        imgs = [torch.from_numpy(np.asarray(Image.open(os.path.join(d, "images", v[0])).convert("RGB"),
                                            dtype=np.float32) / 255.0).permute(2, 0, 1) for v in views]
        K = torch.from_numpy(np.stack([v[1] for v in views]))
        R = torch.from_numpy(np.stack([v[2] for v in views]))
        t = torch.from_numpy(np.stack([v[3] for v in views]))
        o = s2s.run(model, torch.stack(imgs), K, R, t, ablation=ablation, sampler=sampler)
        os.makedirs(os.path.join(out, name), exist_ok=True)
        for v, depth in zip(views, o["depth"]):
            np.save(os.path.join(out, name, os.path.splitext(v[0])[0] + ".npy"), depth.to(torch.float32).numpy())
        print(f"{name}: {len(views)} views, ablation {ablation}")


def read_colmap_binary(sparse):
    """cameras.bin (PINHOLE / SIMPLE_PINHOLE), images.bin, points3D.bin (tracks)."""
    def read(f, fmt):
        return struct.unpack("<" + fmt, f.read(struct.calcsize("<" + fmt)))
    cams = {}
    with open(os.path.join(sparse, "cameras.bin"), "rb") as f:
        for _ in range(read(f, "Q")[0]):
            cid, model, w, h = read(f, "iiQQ")
            n = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8}[model]
            p = read(f, "d" * n)
            fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if model in (0, 2, 3) else p[:4]
            cams[cid] = (fx, fy, cx, cy, w, h)
    images = {}
    with open(os.path.join(sparse, "images.bin"), "rb") as f:
        for _ in range(read(f, "Q")[0]):
            iid, qw, qx, qy, qz, tx, ty, tz, cid = read(f, "idddddddi")
            name = b""
            while (c := f.read(1)) != b"\0":
                name += c
            n2d = read(f, "Q")[0]
            f.read(24 * n2d)
            from data import quaternion_to_matrix
            images[iid] = (name.decode(), quaternion_to_matrix(qw, qx, qy, qz), np.array([tx, ty, tz]), cams[cid])
    points = []
    with open(os.path.join(sparse, "points3D.bin"), "rb") as f:
        for _ in range(read(f, "Q")[0]):
            _, x, y, z, _, _, _, _ = read(f, "QdddBBBd")
            n = read(f, "Q")[0]
            track = read(f, "ii" * n)
            points.append((np.array([x, y, z]), sorted(set(track[0::2]))))
    return images, points


def sparse_agreement(sparse, pred, tolerance=0.05):
    images, points = read_colmap_binary(sparse)
    tally = {iid: [0, 0, 0] for iid in images}
    depth = {}
    for iid, (name, *_rest) in images.items():
        depth[iid] = np.load(os.path.join(pred, "depth", os.path.splitext(name)[0] + ".npy"))
    for X, track in points:
        for iid in track:
            name, R, t, (fx, fy, cx, cy, w, h) = images[iid]
            c = R @ X + t
            if c[2] <= 0:
                continue
            u, v = fx * c[0] / c[2] + cx, fy * c[1] / c[2] + cy
            if not (0 <= u < w and 0 <= v < h):
                continue
            d = depth[iid]
            di = d[int(v * d.shape[0] / h), int(u * d.shape[1] / w)]
            tally[iid][0] += 1
            if np.isfinite(di) and di > 0:
                tally[iid][1] += 1
                tally[iid][2] += abs(di - c[2]) / c[2] < tolerance
    total = np.sum(list(tally.values()), axis=0)
    print(f"{'view':<16}{'points':>8}{'with depth':>12}{'within 5%':>11}")
    for iid, (name, *_r) in sorted(images.items(), key=lambda kv: kv[1][0]):
        n, covered, good = tally[iid]
        print(f"{name:<16}{n:>8}{covered / max(n, 1):>12.3f}{good / max(n, 1):>11.3f}")
    print(f"{'all':<16}{total[0]:>8}{total[1] / total[0]:>12.3f}{total[2] / total[0]:>11.3f}")
    return total


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights")
    p.add_argument("--scenes")
    p.add_argument("--out")
    p.add_argument("--sampler", default="formula", choices=("formula", "grid_sample"))
    p.add_argument("--sparse-agreement", metavar="COLMAP_SPARSE")
    p.add_argument("--pred", help="a reconstruction's output folder (with --sparse-agreement)")
    p.add_argument("--threads", type=int)
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.sparse_agreement:
        sparse_agreement(a.sparse_agreement, a.pred)
    else:
        if not (a.weights and a.scenes and a.out):
            p.error("--weights, --scenes and --out are required")
        predict_scenes(a.weights, a.scenes, a.out, a.sampler)


if __name__ == "__main__":
    main()
