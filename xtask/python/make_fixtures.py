#!/usr/bin/env python3
"""Generate the PyTorch fixtures for the S2S-MVS tiny network (see README.md).

    python3 xtask/python/make_fixtures.py [OUT_DIR]   # default tests/fixtures

Writes
  tests/fixtures/network_tiny.safetensors             weights (F32, §6 names, torch-style
                                                       file with num_batches_tracked)
  tests/fixtures/network_tiny_io.safetensors          inputs (input.*) and PyTorch's
                                                       intermediates and outputs (output.*)
  tests/fixtures/network_tiny_da2_bf16.safetensors    same weights, BF16, DA2 `pretrained.`
                                                       prefix (+ mask_token)
  tests/fixtures/network_tiny_da2_bf16_io.safetensors output.depth of the bf16 model
Weights and data live in separate files so that the weights files are exactly what a
strict §6 loader must accept.
Deterministic: torch.manual_seed, CPU, float64 geometry; rerunning reproduces the files
(up to torch-version-dependent float32 kernel rounding in the network part).
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors import safe_open

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import s2smvs_torch as s2s  # noqa: E402
from safetensors_io import save_file  # noqa: E402

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
# Output directory: tests/fixtures, or the first command-line argument.
FIXTURES = os.path.abspath(sys.argv[1]) if len(sys.argv) > 1 else os.path.join(ROOT, "tests", "fixtures")
MAIN_FILE = os.path.join(FIXTURES, "network_tiny.safetensors")
MAIN_IO_FILE = os.path.join(FIXTURES, "network_tiny_io.safetensors")
BF16_FILE = os.path.join(FIXTURES, "network_tiny_da2_bf16.safetensors")
BF16_IO_FILE = os.path.join(FIXTURES, "network_tiny_da2_bf16_io.safetensors")

V, H, W = 3, 56, 84
SEED = 20240607


# ----------------------------------------------------------------------------------------
# Scene: analytic ray casting of a textured wall, floor, box and sphere
# ----------------------------------------------------------------------------------------


def look_at(centre, target, roll=0.0):
    """World-to-camera R, t (COLMAP: x right, y down, z forward) for a camera at `centre`
    looking at `target`, world y pointing down; `roll` radians about the optical axis."""
    c = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    down = np.array([0.0, 1.0, 0.0])
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    cr, sr = math.cos(roll), math.sin(roll)
    Rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    R = Rz @ R
    t = -R @ c
    return R, t


def scene_cameras():
    # Positions with a real baseline (~0.3-0.5) around a view 0 that is itself off the
    # world origin and rotated, so that the §0 rebasing is not a no-op.
    cams = [
        ((0.10, -0.20, -0.50), (0.05, 0.35, 4.5), 0.03),
        ((-0.30, -0.28, -0.42), (0.00, 0.30, 4.6), -0.05),
        ((0.48, -0.10, -1.05), (0.15, 0.40, 4.4), 0.08),
    ]
    intr = [(72.0, 72.0, 42.3, 27.6), (70.0, 71.0, 41.5, 28.4), (75.0, 74.0, 43.0, 27.0)]
    K = np.zeros((V, 3, 3))
    R = np.zeros((V, 3, 3))
    t = np.zeros((V, 3))
    for i, ((c, tg, roll), (fx, fy, cx, cy)) in enumerate(zip(cams, intr)):
        K[i] = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
        R[i], t[i] = look_at(c, tg, roll)
    return K, R, t


def texture(p, sid):
    """Smooth procedural RGB texture of a world point p [...,3] on surface `sid`."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    base = {0: (0.55, 0.5, 0.45), 1: (0.45, 0.5, 0.4), 2: (0.7, 0.35, 0.3),
            3: (0.3, 0.45, 0.7)}[sid]
    f = {0: (3.1, 2.3), 1: (2.7, 3.9), 2: (6.0, 5.3), 3: (7.0, 4.0)}[sid]
    a = np.sin(f[0] * x + 0.7 * sid) * np.sin(f[1] * (y + z))
    b = np.sin(1.9 * f[1] * x - 1.3 * f[0] * z + 0.4 * y)
    cc = np.sin(4.3 * x + 5.1 * y + 2.2 * z + sid)
    rgb = np.stack([base[0] + 0.22 * a + 0.12 * b + 0.05 * cc,
                    base[1] + 0.18 * b - 0.10 * a + 0.06 * cc,
                    base[2] + 0.20 * cc + 0.08 * a - 0.05 * b], axis=-1)
    return rgb


def render(K, R, t):
    """Ray-cast each pixel centre (x+0.5, y+0.5). Returns images [V,3,H,W] in [0,1] and
    the ground-truth depth [V,H,W] (unused by the fixture, handy for debugging)."""
    box_lo = np.array([-0.9, 0.2, 3.6])
    box_hi = np.array([0.2, 1.2, 4.4])
    sph_c = np.array([0.85, 0.55, 4.9])
    sph_r = 0.55
    light = np.array([0.3, -0.8, -0.5])
    light /= np.linalg.norm(light)
    imgs = np.zeros((V, 3, H, W))
    depths = np.zeros((V, H, W))
    xs, ys = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    for i in range(V):
        cam = np.stack([(xs - K[i, 0, 2]) / K[i, 0, 0], (ys - K[i, 1, 2]) / K[i, 1, 1],
                        np.ones_like(xs)], axis=-1)
        d = cam @ R[i]  # R^T cam (row vectors)
        o = -R[i].T @ t[i]
        best = np.full((H, W), np.inf)
        sid = np.zeros((H, W), dtype=int)
        normal = np.zeros((H, W, 3))
        # wall z = 6.2
        tw = (6.2 - o[2]) / d[..., 2]
        m = (tw > 0) & (tw < best)
        best[m], sid[m] = tw[m], 0
        normal[m] = [0, 0, -1]
        # floor y = 1.2 (y down)
        with np.errstate(divide="ignore", invalid="ignore"):
            tf = (1.2 - o[1]) / d[..., 1]
        m = (tf > 0) & (tf < best)
        best[m], sid[m] = tf[m], 1
        normal[m] = [0, -1, 0]
        # box (slab method)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (box_lo - o) / d
            t2 = (box_hi - o) / d
        tmin = np.minimum(t1, t2)
        tmax = np.maximum(t1, t2)
        tn = tmin.max(-1)
        tx = tmax.min(-1)
        m = (tn <= tx) & (tn > 0) & (tn < best)
        best[m], sid[m] = tn[m], 2
        axis = tmin.argmax(-1)
        nb = np.zeros((H, W, 3))
        np.put_along_axis(nb, axis[..., None], -np.sign(np.take_along_axis(d, axis[..., None], -1)), -1)
        normal[m] = nb[m]
        # sphere
        oc = o - sph_c
        bq = (d * oc).sum(-1)
        aq = (d * d).sum(-1)
        cq = (oc * oc).sum() - sph_r ** 2
        disc = bq * bq - aq * cq
        ts = (-bq - np.sqrt(np.maximum(disc, 0))) / aq
        m = (disc > 0) & (ts > 0) & (ts < best)
        best[m], sid[m] = ts[m], 3
        pts = o + best[..., None] * d
        ns = (pts - sph_c) / sph_r
        normal[m] = ns[m]
        rgb = np.zeros((H, W, 3))
        for s in range(4):
            ms = sid == s
            rgb[ms] = texture(pts[ms], s)
        shade = 0.65 + 0.35 * np.abs((normal * light).sum(-1))
        rgb = np.clip(rgb * shade[..., None], 0.0, 1.0)
        imgs[i] = rgb.transpose(2, 0, 1)
        depths[i] = best  # camera z of d is 1, so the ray parameter is the depth
    return imgs, depths


# ----------------------------------------------------------------------------------------
# Weights with realistic statistics
# ----------------------------------------------------------------------------------------


def init_weights(model: s2s.S2SMVS, images_norm: torch.Tensor):
    """Deterministic random weights keeping activations O(1): linear/conv weights
    N(0, 1/fan_in) (He for the ReLU ResNet), biases N(0, 0.1^2), LayerNorm affine
    1 + N(0, 0.1^2) / N(0, 0.05^2), LayerScale gammas U(0.1, 1), pos_embed / cls_token
    N(0, 0.5^2), BatchNorm affine U(0.5, 1.5) / N(0, 0.1^2) and running statistics
    calibrated on the fixture images (then perturbed), so the eval-mode BN is realistic."""
    g = torch.Generator().manual_seed(SEED + 1)

    def normal_(p, std):
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=g) * std)

    def uniform_(p, lo, hi):
        with torch.no_grad():
            p.copy_(lo + (hi - lo) * torch.rand(p.shape, generator=g))

    for name, mod in model.named_modules():
        if isinstance(mod, nn.Linear):
            normal_(mod.weight, 1.0 / math.sqrt(mod.in_features))
            normal_(mod.bias, 0.1)
        elif isinstance(mod, nn.ConvTranspose2d):
            # stride == kernel: each output pixel sees in_channels inputs
            normal_(mod.weight, 1.0 / math.sqrt(mod.in_channels))
            normal_(mod.bias, 0.1)
        elif isinstance(mod, nn.Conv2d):
            fan_in = mod.in_channels * mod.kernel_size[0] * mod.kernel_size[1]
            gain = 2.0 if name.startswith("matcher") else 1.0
            normal_(mod.weight, math.sqrt(gain / fan_in))
            if mod.bias is not None:
                normal_(mod.bias, 0.1)
        elif isinstance(mod, nn.LayerNorm):
            with torch.no_grad():
                mod.weight.copy_(1.0 + 0.1 * torch.randn(mod.weight.shape, generator=g))
            normal_(mod.bias, 0.05)
        elif isinstance(mod, nn.BatchNorm2d):
            uniform_(mod.weight, 0.5, 1.5)
            normal_(mod.bias, 0.1)
        elif isinstance(mod, s2s.LayerScale):
            uniform_(mod.gamma, 0.1, 1.0)
    enc = model.encoder
    normal_(enc.cls_token, 0.5)
    normal_(enc.pos_embed, 0.5)
    normal_(enc.mask_token, 0.02)

    # BatchNorm calibration: one train-mode pass with momentum=None sets every running
    # statistic to the batch statistic of its actual input; then perturb a little so the
    # eval-mode BN is not exactly a whitening.
    bns = [m for m in model.matcher.modules() if isinstance(m, nn.BatchNorm2d)]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None
    model.matcher.train()
    with torch.no_grad():
        model.matcher(images_norm)
    model.matcher.eval()
    for bn in bns:
        bn.momentum = 0.1
        with torch.no_grad():
            std = bn.running_var.sqrt()
            bn.running_mean.add_(0.1 * std * torch.randn(std.shape, generator=g))
            bn.running_var.mul_(0.8 + 0.45 * torch.rand(std.shape, generator=g))


# ----------------------------------------------------------------------------------------
# Self-checks of this implementation against the MODEL.md text
# ----------------------------------------------------------------------------------------


def check_bicubic_semantics(model):
    """§5.1: torch's scale_factor bicubic == the spec's explicit formula."""
    p = model.cfg["pos_grid"]
    h, w = H // 14, W // 14
    got = model.encoder.interpolate_pos_embed(h, w)[0, 1:].reshape(h, w, -1).double()
    src = model.encoder.pos_embed[0, 1:].reshape(p, p, -1).double()
    a = -0.75

    def cubic(x):
        x = abs(x)
        if x <= 1:
            return ((a + 2) * x - (a + 3)) * x * x + 1
        if x < 2:
            return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
        return 0.0

    def weights(i, sf, n):
        s = (i + 0.5) / sf - 0.5
        f = math.floor(s)
        tt = s - f
        return [(min(max(f + k, 0), n - 1), cubic(tt - k)) for k in (-1, 0, 1, 2)]

    sfy, sfx = (h + 0.1) / p, (w + 0.1) / p
    ref = torch.zeros_like(got)
    for i in range(h):
        for j in range(w):
            for yi, wy in weights(i, sfy, p):
                for xj, wx in weights(j, sfx, p):
                    ref[i, j] += wy * wx * src[yi, xj]
    err = (ref - got).abs().max().item()
    assert err < 1e-5, f"bicubic pos-embed mismatch {err}"
    return err


def check_cost_volume(out, K, feats):
    """§3: one-pass formula == mean over ordered pairs of distinct seeing views, and the
    manual bilinear/trilinear samplers == torch.grid_sample(align_corners=False, border)."""
    Rr, tr = out["R_rebased"], out["t_rebased"]
    lo, hi = out["frustum_lo"], out["frustum_hi"]
    gu, gv, gz = [int(x) for x in out["grid_cells"]]
    vol = out["global_volume"]
    g = torch.Generator().manual_seed(7)
    cu = s2s.cell_centres(lo[0], hi[0], gu)
    cv = s2s.cell_centres(lo[1], hi[1], gv)
    cz = torch.exp(s2s.cell_centres(lo[2], hi[2], gz))
    worst = 0.0
    for _ in range(300):
        k = int(torch.randint(gz, (1,), generator=g))
        j = int(torch.randint(gv, (1,), generator=g))
        i = int(torch.randint(gu, (1,), generator=g))
        p = torch.stack([cu[i] * cz[k], cv[j] * cz[k], cz[k]])
        fs = []
        for vi in range(V):
            x = Rr[vi] @ p + tr[vi]
            if x[2] <= 0:
                continue
            xi = K[vi, 0, 0] * x[0] / x[2] + K[vi, 0, 2]
            yi = K[vi, 1, 1] * x[1] / x[2] + K[vi, 1, 2]
            if not (0 <= xi <= W and 0 <= yi <= H):
                continue
            grid = torch.stack([2 * xi / W - 1, 2 * yi / H - 1]).view(1, 1, 1, 2)
            f = F.grid_sample(feats[vi:vi + 1], grid, mode="bilinear",
                              padding_mode="border", align_corners=False)[0, :, 0, 0]
            fs.append(f)
        n = len(fs)
        if n < 2:
            ref = 0.0
        else:
            ref = sum(float(fs[a] @ fs[b]) for a in range(n) for b in range(n) if a != b)
            ref /= n * (n - 1)
        worst = max(worst, abs(ref - float(vol[k, j, i])))
    assert worst < 1e-12, f"cost formula mismatch {worst}"

    # trilinear sampling vs grid_sample on [1,1,Gz,Gv,Gu]
    vols, inside = out["view_volumes"], out["view_inside"]
    xs = (torch.arange(2 * W // 14, dtype=torch.float64) + 0.5) * W / (2 * W // 14)
    ys = (torch.arange(2 * H // 14, dtype=torch.float64) + 0.5) * H / (2 * H // 14)
    d = s2s.pixel_directions(K, Rr, xs, ys)
    P = out["centres"][:, None, None, None, :] + out["hypotheses"][None, :, None, None, None] * d[:, None]
    z = P[..., 2].clamp_min(1e-300)
    q = torch.stack([P[..., 0] / z, P[..., 1] / z, torch.log(z)], dim=-1)
    nq = 2 * (q - lo) / (hi - lo) - 1  # grid (x=u, y=v, z=log z)
    gs = F.grid_sample(vol[None, None], nq.reshape(1, 1, 1, -1, 3), mode="bilinear",
                       padding_mode="border", align_corners=False).reshape(vols.shape)
    gs = torch.where(inside, gs, torch.zeros_like(gs))
    err3 = (gs - vols).abs().max().item()
    assert err3 < 1e-12, f"trilinear mismatch {err3}"
    return worst, err3


def check_file_names(path, cfg, prefix, dtype):
    exp = s2s.expected_weight_names(cfg, encoder_prefix=prefix)
    nbt = {b + ".num_batches_tracked" for b in s2s.BN_NAMES}
    with safe_open(path, framework="pt") as f:
        meta = f.metadata()
        assert meta["format"] == "s2s-mvs" and meta["format_version"] == "1", meta
        c = json.loads(meta["config"])
        assert list(c.keys()) == list(s2s.CONFIG_KEYS) and c == cfg, c
        keys = set(f.keys())
        weights = keys
        missing = set(exp) - weights
        extra = weights - set(exp) - nbt
        assert not missing and not extra, (sorted(missing), sorted(extra))
        assert nbt <= weights, "num_batches_tracked entries expected (torch-style file)"
        for k in exp:
            tt = f.get_tensor(k)
            assert tuple(tt.shape) == exp[k], (k, tt.shape, exp[k])
            assert tt.dtype == dtype, (k, tt.dtype)
        for k in nbt:
            assert f.get_tensor(k).dtype == torch.int64


# ----------------------------------------------------------------------------------------


def main():
    torch.manual_seed(SEED)
    torch.set_num_threads(min(2, torch.get_num_threads()))
    cfg = dict(s2s.TINY_CONFIG)
    K_np, R_np, t_np = scene_cameras()
    imgs_np, gt_depth = render(K_np, R_np, t_np)
    images = torch.tensor(imgs_np, dtype=torch.float32)
    K = torch.tensor(K_np, dtype=torch.float64)
    R = torch.tensor(R_np, dtype=torch.float64)
    t = torch.tensor(t_np, dtype=torch.float64)
    # The fixture stores F32 cameras; run the model on exactly those (rounded) values.
    K32, R32, t32 = K.float(), R.float(), t.float()

    model = s2s.S2SMVS(cfg)
    init_weights(model, s2s.normalise_images(images))
    model.eval()

    out = s2s.run(model, images, K32.double(), R32.double(), t32.double())

    bic = check_bicubic_semantics(model)
    cost_err, tri_err = check_cost_volume(out, K32.double(), out["matcher_features"].double())

    # Which §3 box rules were exercised (z floor drop, u/v clamp).
    xs4 = 4.0 * torch.arange(W // 4, dtype=torch.float64) + 2.0
    ys4 = 4.0 * torch.arange(H // 4, dtype=torch.float64) + 2.0
    d4 = s2s.pixel_directions(K32.double(), out["R_rebased"], xs4, ys4)
    P4 = out["centres"][:, None, None, None, :] + out["hypotheses"][None, :, None, None, None] * d4[:, None]
    z4 = P4[..., 2]
    keep4 = z4 > 0.05 * out["depth_range"][0]
    n_drop = int((~keep4).sum())
    uv4 = P4[..., :2][keep4] / z4[keep4][:, None]
    n_clamp = int((uv4.abs() > 3).any(-1).sum())

    # Margin analysis: per-view samples within 1e-3 cells of a box face (where an
    # implementation's rounding could flip the inside test) are reported for the Rust test.
    margin = out["view_margin"]
    near_face = (margin.abs() < 1e-3)
    seeing = out["global_seeing"]

    # ---- main fixture ----
    tensors = {k: v.detach().float().contiguous() if v.is_floating_point() else v.contiguous()
               for k, v in model.state_dict().items()}
    io = {}
    io["input.images"] = images.contiguous()
    io["input.K"] = K32.contiguous()
    io["input.R"] = R32.contiguous()
    io["input.t"] = t32.contiguous()
    o = {
        "depth_range": out["depth_range"],
        "ray_map": out["ray_map"],
        "matcher_features": out["matcher_features"],
        "frustum_lo": out["frustum_lo"],
        "frustum_hi": out["frustum_hi"],
        "grid_cells": out["grid_cells"],
        "global_volume": out["global_volume"],
        "view_volumes": out["view_volumes"],
        "encoder_tokens": out["encoder_tokens"],
        "merged_tokens": out["merged_tokens"],
        "head_raw": out["head_raw"],
        "depth": out["depth"],
        "points": out["points"],
        "points_head": out["points_head"],
        "confidence": out["confidence"],
    }
    for i, st in enumerate(out["trunk_steps"]):
        o[f"trunk_step{i + 1}"] = st
    for k, v in o.items():
        io["output." + k] = v.detach().to(torch.float32).contiguous()
    meta = {"format": "s2s-mvs", "format_version": "1", "config": json.dumps(cfg)}
    os.makedirs(FIXTURES, exist_ok=True)
    save_file(tensors, MAIN_FILE, metadata=meta)
    save_file(io, MAIN_IO_FILE, metadata={"fixture": "inputs and PyTorch outputs for " + os.path.basename(MAIN_FILE)})

    # ---- DA2-prefixed BF16 fixture ----
    bf = {}
    widened = {}
    for k, v in model.state_dict().items():
        name = "pretrained." + k[len("encoder."):] if k.startswith("encoder.") else k
        if v.is_floating_point():
            vb = v.detach().to(torch.bfloat16).contiguous()
            bf[name] = vb
            widened[k] = vb.to(torch.float32)
        else:
            bf[name] = v.contiguous()
            widened[k] = v
    model_bf = s2s.S2SMVS(cfg)
    model_bf.load_state_dict(widened)
    model_bf.eval()
    out_bf = s2s.run(model_bf, images, K32.double(), R32.double(), t32.double())
    save_file(bf, BF16_FILE, metadata=meta)
    save_file({"output.depth": out_bf["depth"].to(torch.float32).contiguous()}, BF16_IO_FILE,
              metadata={"fixture": "PyTorch output for " + os.path.basename(BF16_FILE)})

    # ---- reload + §6 name checks ----
    check_file_names(MAIN_FILE, cfg, "encoder.", torch.float32)
    check_file_names(BF16_FILE, cfg, "pretrained.", torch.bfloat16)
    with safe_open(MAIN_IO_FILE, framework="pt") as f:
        assert torch.equal(f.get_tensor("output.depth"), o["depth"].float())
        assert torch.equal(f.get_tensor("input.images"), images)

    # ---- report ----
    def stats(x):
        x = x.double()
        return f"mean {x.mean():+.3f} std {x.std():.3f} min {x.min():+.3f} max {x.max():+.3f}"

    print(f"torch {torch.__version__}")
    print(f"bicubic pos-embed vs explicit formula: {bic:.2e}")
    print(f"cost formula vs pairwise mean: {cost_err:.2e}; trilinear vs grid_sample: {tri_err:.2e}")
    print("depth range", out["depth_range"].tolist(), "scale", float(out["scale"]))
    print("gt depth range", gt_depth.min(), gt_depth.max())
    print("frustum lo", out["frustum_lo"].tolist(), "hi", out["frustum_hi"].tolist())
    print(f"box points: {P4[..., 0].numel()} total, {n_drop} dropped by the z floor, {n_clamp} u/v-clamped")
    print("grid cells", out["grid_cells"].tolist())
    print("seeing views histogram", [int((seeing == n).sum()) for n in range(V + 1)])
    print("global volume", stats(out["global_volume"]))
    print("view volumes", stats(out["view_volumes"]), "inside",
          int(out["view_inside"].sum()), "/", out["view_inside"].numel(),
          "near face (<1e-3 cell)", int(near_face.sum()),
          "min |margin| of inside", float(margin[out["view_inside"]].abs().min()))
    for k in ("matcher_features", "encoder_tokens", "merged_tokens", "head_raw", "depth",
              "confidence"):
        print(f"{k:18s}", stats(out[k]))
    for i, st in enumerate(out["trunk_steps"]):
        print(f"trunk_step{i + 1:<8d}", stats(st))
    dd = (out_bf["depth"] - out["depth"]).abs() / out["depth"]
    print(f"bf16 vs f32 depth: max rel diff {dd.max():.3e}")
    for p in (MAIN_FILE, MAIN_IO_FILE, BF16_FILE, BF16_IO_FILE):
        print(p, os.path.getsize(p), "bytes")


if __name__ == "__main__":
    main()
