#!/usr/bin/env python3
"""Run weights on scenes with the PyTorch model and write the depth maps for scoring.

    python3 xtask/python/evaluate.py --weights FILE --scenes DIR --out PRED_DIR
    cargo xtask eval-table --scenes DIR --weights FILE --pred "(d) no ray map=PRED_DIR"

For each scene folder of DIR (write_scene's layout, all views one sample, view 0 first, at
the scene's own size), writes PRED_DIR/<scene>/<stem>.npy (f32 [H, W] depth). The forward
leaves out the prior the file's `training.ablation` names (s2smvs_torch.ABLATIONS): such
weights are only meaningful with the forward they were trained with, which the engine
does not have. Scores come from `cargo xtask eval-table`, the engine's own §7 metrics.
"""

from __future__ import annotations

import argparse
import json
import os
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


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--scenes", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--sampler", default="formula", choices=("formula", "grid_sample"))
    p.add_argument("--threads", type=int)
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    predict_scenes(a.weights, a.scenes, a.out, a.sampler)


if __name__ == "__main__":
    main()
