#!/usr/bin/env python3
"""Train S2S-MVS (the model of s2smvs_torch.py, MODEL.md §0-§6) with the paper's recipe.

    python3 xtask/python/train.py --data scenes:DIR [--data blendedmvs:DIR ...] \\
        --config tiny --size 112x168 --views 4 --batch 2 --steps 3000 --out RUN_DIR
    torchrun --nproc_per_node N xtask/python/train.py ...    # many processes / machines
    python3 xtask/python/train.py --out RUN_DIR --export FILE [--export-dtype f16]

Loss: losses.py (L = L_depth + L_pmap + L_normal; its header gives the readings of the
paper). Optimiser AdamW (weight decay on matrices and kernels only), learning rate from
--lr (1e-4, the paper's) with a linear warm-up and a cosine decay to 0 at --steps, global
gradient-norm clipping (--clip). A step takes --batch samples (the global batch: under
torchrun each of the N processes takes --batch/N of them and DistributedDataParallel
averages the gradients, so N processes make the same update as one).

Checkpoints (RUN_DIR/checkpoint.pt, written atomically every --checkpoint-every steps and
at the end) hold the model, the optimiser, the scheduler, every RNG state and the data
position; rerunning the same command resumes exactly where it stopped (the step's update
is the one an uninterrupted run makes, bit for bit on CPU). The data order is a pure
function of --seed and the epoch: a permutation of the samples per epoch.
RUN_DIR also gets `history.jsonl` (the loss terms per step), `loss.png` (the curve) and
`args.json`. Deterministic on CPU for a seed and a thread count (--threads).

Initialisation, never downloaded: --init-encoder FILE (a Depth-Anything-V2 checkpoint,
`pretrained.*` names, or a DINOv2 ViT state dict; .pth or .safetensors) and
--init-matcher FILE (a torchvision resnet18 state dict); everything else starts from
PyTorch's default initialisation under --seed.

--export FILE writes the latest checkpoint's weights as MODEL.md §6 safetensors (F32 or
F16) with the `training` metadata entry: size, views, data, steps, seed, losses, commit.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import subprocess
import sys
import time

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import s2smvs_torch as s2s  # noqa: E402
from data import MultiViewDataset  # noqa: E402
from losses import s2smvs_loss  # noqa: E402
from safetensors_io import save_file  # noqa: E402

TERMS = ("loss", "depth", "pmap", "normal")

# The configs a run may name; any other §6 config can be given as a JSON file.
CONFIGS = {
    "tiny": s2s.TINY_CONFIG,
    "base": s2s.BASE_CONFIG,
    # Between the two: what 2 CPU cores train in hours at 112 x 168.
    "small": {
        "dim": 96, "heads": 4, "encoder_depth": 4, "mlp_ratio": 4, "patch": 14,
        "pos_grid": 8, "hypotheses": 32, "steps": 3, "head_steps": [1, 2, 3, 3],
        "head_features": 32, "head_channels": [16, 32, 64, 128],
    },
}

# Parameters that no forward uses (MODEL.md §6: `mask_token` is unused, refinenet4 has no
# skip so its resConfUnit1 never runs): frozen, so that DDP needs no unused-parameter scan.
UNUSED = ("encoder.mask_token", "head.scratch.refinenet4.resConfUnit1.")
ABLATION_UNUSED = {
    "none": (),
    "no_ray_map": ("ray_embed.", "ray_merge."),
    "no_cost_volume": ("matcher.", "cost_embed.", "cost_merge."),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", action="append", default=[],
                   help="LAYOUT:DIR, LAYOUT one of scenes, blendedmvs (a bare DIR is scenes); repeatable")
    p.add_argument("--config", default="tiny", help="tiny, small, base or a JSON file with a §6 config")
    p.add_argument("--size", default="112x168", help="training size HxW, multiples of 28")
    p.add_argument("--views", type=int, default=4, help="views per sample")
    p.add_argument("--batch", type=int, default=2, help="samples per step (global)")
    p.add_argument("--steps", type=int, default=1000, help="optimiser steps")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--warmup", type=int, default=None, help="warm-up steps (default: 5%% of --steps)")
    p.add_argument("--weight-decay", type=float, default=0.05)
    p.add_argument("--clip", type=float, default=1.0, help="global gradient-norm clip")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ablation", default="none", choices=s2s.ABLATIONS,
                   help="leave a prior out (the paper's Table 2); see s2smvs_torch.ABLATIONS")
    p.add_argument("--sampler", default="grid_sample", choices=("grid_sample", "formula"),
                   help="feature sampling of the cost volume (s2smvs_torch.global_cost_volume)")
    p.add_argument("--init-encoder", help="DA2 checkpoint (pretrained.*) or DINOv2 ViT state dict")
    p.add_argument("--init-matcher", help="torchvision resnet18 state dict")
    p.add_argument("--out", required=True, help="run folder (checkpoint, history, loss.png)")
    p.add_argument("--checkpoint-every", type=int, default=50)
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop (with a checkpoint) once this step is reached; resuming continues")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--export", help="write the checkpoint's weights as §6 safetensors and exit")
    p.add_argument("--export-dtype", default="f32", choices=("f32", "f16"))
    p.add_argument("--export-note", default=None,
                   help="text for the training entry's `data_note` (e.g. how the data was made)")
    a = p.parse_args(argv)
    h, _, w = a.size.lower().partition("x")
    if not (h.isdigit() and w.isdigit()) or int(h) % 28 or int(w) % 28 or not int(h) or not int(w):
        p.error(f"--size {a.size}: expected HxW, both positive multiples of 28")
    a.hw = (int(h), int(w))
    if a.warmup is None:
        a.warmup = max(1, a.steps // 20)
    return a


def load_config(name: str) -> dict:
    if name in CONFIGS:
        return dict(CONFIGS[name])
    with open(name) as f:
        cfg = json.load(f)
    if tuple(cfg) != s2s.CONFIG_KEYS:
        raise SystemExit(f"{name}: a §6 config has exactly the keys {list(s2s.CONFIG_KEYS)}")
    return cfg


# ----------------------------------------------------------------------------------------
# Model, initialisation
# ----------------------------------------------------------------------------------------


def build_model(cfg, seed: int, ablation: str) -> s2s.S2SMVS:
    torch.manual_seed(seed)
    model = s2s.S2SMVS(cfg)
    with torch.no_grad():
        # timm / DINOv2 initialisation of the token parameters (zeros from the module).
        nn.init.trunc_normal_(model.encoder.pos_embed, std=0.02)
        nn.init.normal_(model.encoder.cls_token, std=1e-6)
    freeze = UNUSED + ABLATION_UNUSED[ablation]
    for name, param in model.named_parameters():
        if name.startswith(freeze):
            param.requires_grad_(False)
    # Always eval mode: the matcher's BatchNorm uses (and keeps) its running statistics,
    # as the engine folds them into the convolutions (MODEL.md §3). No dropout anywhere.
    return model.eval()


def read_state_dict(path: str) -> dict:
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file
        return load_file(path)
    sd = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("model", "state_dict"):  # common wrappers
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    return sd


def init_from(model: s2s.S2SMVS, path: str, part: str):
    """Copies `part` (encoder or matcher) from a published checkpoint; every tensor of the
    part must be there with its shape, and nothing of the file's part may be left over."""
    sd = read_state_dict(path)
    module = getattr(model, part)
    own = module.state_dict()
    if part == "encoder":
        prefixes = ("pretrained.", "encoder.", "backbone.", "")
        # DA2 files also hold the depth head; DINOv2 hub files nothing else.
        src = next((
            {k[len(p):]: v for k, v in sd.items() if k.startswith(p)} for p in prefixes
            if any(k.startswith(p) and k[len(p):] in own for k in sd)), {})
    else:
        src = {k: v for k, v in sd.items() if k.split(".")[0] in ("conv1", "bn1", "layer1")}
        src = {k: v for k, v in src.items() if k in own or not k.endswith("num_batches_tracked")}
    if not src:
        raise SystemExit(f"--init-{part} {path}: none of its tensors has a name of the {part} "
                         f"(e.g. {next(iter(own))})")
    for k, v in own.items():
        if k not in src:
            if k == "mask_token":
                continue  # unused by the network (§6); DA2 files may lack it
            raise SystemExit(f"--init-{part} {path}: tensor `{k}` is missing")
        if tuple(src[k].shape) != tuple(v.shape):
            raise SystemExit(f"--init-{part} {path}: tensor `{k}` has shape {list(src[k].shape)}, "
                             f"the config needs {list(v.shape)}")
    extra = sorted(k for k in src if k not in own)
    if extra:
        raise SystemExit(f"--init-{part} {path}: tensor `{extra[0]}` is not part of the {part} "
                         "(a ViT with registers or another architecture?)")
    with torch.no_grad():
        for k, v in own.items():
            if k in src:
                v.copy_(src[k].to(v.dtype))
    return len(src)


def param_groups(model, weight_decay):
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (decay if p.ndim >= 2 and "pos_embed" not in name and "cls_token" not in name
         else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def lr_lambda(warmup: int, total: int):
    def f(step):  # step = number of updates done so far
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return f


# ----------------------------------------------------------------------------------------
# Data order, distributed
# ----------------------------------------------------------------------------------------


def epoch_order(n: int, seed: int, epoch: int) -> list:
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return torch.randperm(n, generator=g).tolist()


def global_batch(n: int, seed: int, position: int, batch: int) -> list:
    """Sample indices of the step that starts at data position `position` (samples seen
    so far); batches run across epoch boundaries."""
    out = []
    while len(out) < batch:
        epoch, at = divmod(position, n)
        out.append(epoch_order(n, seed, epoch)[at])
        position += 1
    return out


class Dist:
    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cuda":
            torch.cuda.set_device(self.local_rank)
            self.device = torch.device("cuda", self.local_rank)
        else:
            self.device = torch.device("cpu")
        if self.world > 1:
            dist.init_process_group("nccl" if device == "cuda" else "gloo")

    @property
    def main(self):
        return self.rank == 0

    def barrier(self):
        if self.world > 1:
            dist.barrier()

    def close(self):
        if self.world > 1:
            dist.destroy_process_group()


def to_device(sample, device):
    return (sample.images.to(device), sample.K.to(device), sample.R.to(device),
            sample.t.to(device), sample.depth.to(device))


# ----------------------------------------------------------------------------------------
# Checkpoints, history, plot, export
# ----------------------------------------------------------------------------------------


def rng_state():
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def set_rng_state(state):
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if torch.cuda.is_available() and state["cuda"]:
        torch.cuda.set_rng_state_all(state["cuda"])


def atomic_torch_save(obj, path):
    tmp = f"{path}.tmp-{os.getpid()}"
    torch.save(obj, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_history(path):
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def write_history(path, rows):
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    os.replace(tmp, path)


def smoothed(values, window):
    out, acc = [], 0.0
    for i, v in enumerate(values):
        acc += v
        if i >= window:
            acc -= values[i - window]
        out.append(acc / min(i + 1, window))
    return out


def plot_history(rows, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if not rows:
        return
    steps = [r["step"] for r in rows]
    window = max(1, len(rows) // 50)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for term in TERMS:
        ax.plot(steps, smoothed([r[term] for r in rows], window), label=term, lw=1.2)
    ax.set_xlabel("step")
    ax.set_ylabel(f"loss (mean of {window} steps)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = f"{path}.tmp-{os.getpid()}.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def git_commit():
    try:
        return subprocess.run(["git", "-C", HERE, "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def training_metadata(ck) -> dict:
    a = ck["args"]
    rows = ck["history"]
    tail = rows[-max(1, min(len(rows), 100)):]
    return {
        "size": f"{a['hw'][0]}x{a['hw'][1]}", "views": a["views"],
        "data": a["data"], "samples": ck["samples"], "steps": ck["step"], "batch": a["batch"],
        "seed": a["seed"], "lr": a["lr"], "warmup": a["warmup"], "weight_decay": a["weight_decay"],
        "clip": a["clip"], "config": a["config"], "ablation": a["ablation"],
        "init_encoder": a["init_encoder"], "init_matcher": a["init_matcher"],
        "losses": {t: round(sum(r[t] for r in tail) / len(tail), 5) for t in TERMS},
        "losses_over_steps": len(tail),
        "commit": ck.get("commit", "unknown"), "torch": torch.__version__,
        "trainer": "xtask/python/train.py",
    }


def export(run_dir: str, path: str, dtype: str, note=None):
    ck = torch.load(os.path.join(run_dir, "checkpoint.pt"), map_location="cpu", weights_only=False)
    cfg = ck["config"]
    want = torch.float16 if dtype == "f16" else torch.float32
    tensors = {}
    for k, v in ck["model"].items():
        if k.endswith("num_batches_tracked"):
            continue  # accepted and ignored by §6 readers; not written
        if want == torch.float16 and v.abs().max() > 65504:
            raise SystemExit(f"tensor `{k}` holds values beyond F16's range; export F32")
        tensors[k] = v.to(want).contiguous()
    expected = s2s.expected_weight_names(cfg)
    if set(tensors) != set(expected):
        raise SystemExit(f"checkpoint tensors differ from §6: {sorted(set(tensors) ^ set(expected))[:5]}")
    for k, shape in expected.items():
        assert tuple(tensors[k].shape) == tuple(shape), (k, tensors[k].shape, shape)
    meta = {
        "format": "s2s-mvs", "format_version": "1",
        "config": json.dumps({k: cfg[k] for k in s2s.CONFIG_KEYS}, separators=(",", ":")),
        "training": json.dumps({**training_metadata(ck), **({"data_note": note} if note else {})},
                               separators=(",", ":")),
    }
    tmp = f"{path}.tmp-{os.getpid()}"
    save_file(tensors, tmp, meta)
    os.replace(tmp, path)
    return meta


# ----------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------


def train(a) -> dict:
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    dd = Dist(a.device)
    ck_path = os.path.join(a.out, "checkpoint.pt")
    hist_path = os.path.join(a.out, "history.jsonl")
    if a.batch % dd.world:
        raise SystemExit(f"--batch {a.batch} is not divisible by the {dd.world} processes")
    resumed = os.path.exists(ck_path)
    ck = torch.load(ck_path, map_location="cpu", weights_only=False) if resumed else None
    if ck is not None:
        # The run's identity comes from its checkpoint; a flag that changes the recipe
        # would make the resumed run a different one.
        for key in ("data", "config", "hw", "views", "batch", "steps", "lr", "warmup", "weight_decay",
                    "clip", "seed", "ablation"):
            old, new = (json.loads(json.dumps(v, default=list)) for v in (ck["args"][key], getattr(a, key)))
            if old != new:
                raise SystemExit(f"{ck_path}: resuming with --{key.replace('_', '-')} {new}, "
                                 f"but the run was started with {old}")
    cfg = ck["config"] if ck else load_config(a.config)
    dataset = MultiViewDataset(a.data, a.views, a.hw)
    if len(dataset) == 0:
        raise SystemExit("no training samples")
    model = build_model(cfg, a.seed, a.ablation)
    if not ck:
        if a.init_encoder:
            init_from(model, a.init_encoder, "encoder")
        if a.init_matcher:
            init_from(model, a.init_matcher, "matcher")
    model.to(dd.device)
    opt = torch.optim.AdamW(param_groups(model, a.weight_decay), lr=a.lr, betas=(0.9, 0.999), eps=1e-8)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(a.warmup, a.steps))
    step, position, history = 0, 0, []
    if ck:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        set_rng_state(ck["rng"])
        step, position, history = ck["step"], ck["samples"], ck["history"]
    else:
        torch.manual_seed(a.seed + 1)
        np.random.seed(a.seed)
        random.seed(a.seed)
    net = model
    if dd.world > 1:
        net = nn.parallel.DistributedDataParallel(
            model, device_ids=[dd.local_rank] if dd.device.type == "cuda" else None)
    if dd.main:
        os.makedirs(a.out, exist_ok=True)
        with open(os.path.join(a.out, "args.json"), "w") as f:
            json.dump(vars(a), f, indent=1, default=list)
    # History on disk is what the checkpoint holds: rows past it belong to steps that the
    # resumed run makes again.
    if dd.main:
        write_history(hist_path, history)
    commit = ck.get("commit", git_commit()) if ck else git_commit()
    per_rank = a.batch // dd.world
    stop = min(a.steps, a.stop_after) if a.stop_after else a.steps

    bar = None
    if dd.main and not a.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=a.steps, initial=step, dynamic_ncols=True, desc=os.path.basename(a.out.rstrip("/")))

    def save():
        if dd.main:
            atomic_torch_save({
                "model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "rng": rng_state(), "step": step, "samples": position, "history": history, "config": cfg,
                "args": {**vars(a), "hw": list(a.hw)}, "commit": commit,
            }, ck_path)
            write_history(hist_path, history)
            plot_history(history, os.path.join(a.out, "loss.png"),
                         f"{os.path.basename(a.out.rstrip('/'))}: {a.config} {a.hw[0]}x{a.hw[1]}, "
                         f"{a.views} views, batch {a.batch}, ablation {a.ablation}")
        dd.barrier()

    while step < stop:
        t0 = time.time()
        indices = global_batch(len(dataset), a.seed, position, a.batch)
        mine = indices[dd.rank * per_rank:(dd.rank + 1) * per_rank]
        opt.zero_grad(set_to_none=True)
        sums = torch.zeros(len(TERMS), dtype=torch.float64)
        for j, i in enumerate(mine):
            images, K, R, t, depth = to_device(dataset[i], dd.device)
            last = j == len(mine) - 1
            # DDP reduces the gradients in the last backward of the step only.
            ctx = net.no_sync() if dd.world > 1 and not last else _Null()
            with ctx:
                out = net(images, K, R, t, ablation=a.ablation, sampler=a.sampler)
                terms = s2smvs_loss(out, depth)
                (terms["loss"] / per_rank).backward()
            sums += torch.tensor([float(terms[k].detach()) for k in TERMS], dtype=torch.float64)
        grad_norm = float(torch.nn.utils.clip_grad_norm_(
            [p for p in model.parameters() if p.requires_grad], a.clip))
        lr = opt.param_groups[0]["lr"]
        opt.step()
        sched.step()
        step += 1
        position += a.batch
        if dd.world > 1:
            dist.all_reduce(sums)
        means = (sums / a.batch).tolist()
        row = {"step": step, **{k: round(v, 6) for k, v in zip(TERMS, means)},
               "lr": lr, "grad_norm": round(grad_norm, 5), "seconds": round(time.time() - t0, 3)}
        history.append(row)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{means[0]:.3f}", depth=f"{means[1]:.3f}", pmap=f"{means[2]:.3f}",
                            normal=f"{means[3]:.3f}", lr=f"{lr:.1e}")
        if step % a.checkpoint_every == 0 or step == stop:
            save()
    if bar is not None:
        bar.close()
    if step == stop and not os.path.exists(ck_path):
        save()
    dd.close()
    return {"step": step, "samples": position, "model": model}


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def main(argv=None):
    a = parse_args(argv)
    if a.export:
        meta = export(a.out, a.export, a.export_dtype, a.export_note)
        print(f"wrote {a.export}: training {meta['training']}")
        return
    if not a.data:
        raise SystemExit("--data is required to train")
    train(a)


if __name__ == "__main__":
    main()
