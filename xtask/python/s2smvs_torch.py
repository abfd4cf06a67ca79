"""Independent PyTorch implementation of S2S-MVS as /shared/spec/MODEL.md defines it.

Used to generate the test fixtures (tests/fixtures/*.safetensors) and by the trainer
(train.py); never a runtime or CI dependency. Written from MODEL.md (§0-§6), not from the
Rust code. Section numbers in the comments refer to MODEL.md.

Precision: the geometry (rebasing, depth range, ray directions, frustum box, global cost
volume, per-view volumes, depth -> points) runs in float64; the network runs in float32.
Tensors crossing into the network (ray map, per-view volumes) are cast to float32, the
matcher features are computed in float32 and widened to float64 for the cost volume.

`model.state_dict()` keys are exactly the §6 names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)

# §6: the config JSON holds exactly these keys, in this order.
CONFIG_KEYS = (
    "dim", "heads", "encoder_depth", "mlp_ratio", "patch", "pos_grid", "hypotheses",
    "steps", "head_steps", "head_features", "head_channels",
)

BASE_CONFIG = {
    "dim": 768, "heads": 12, "encoder_depth": 12, "mlp_ratio": 4, "patch": 14,
    "pos_grid": 37, "hypotheses": 128, "steps": 5, "head_steps": [2, 3, 4, 5],
    "head_features": 128, "head_channels": [96, 192, 384, 768],
}

TINY_CONFIG = {
    "dim": 64, "heads": 2, "encoder_depth": 2, "mlp_ratio": 4, "patch": 14,
    "pos_grid": 4, "hypotheses": 16, "steps": 2, "head_steps": [1, 1, 2, 2],
    "head_features": 16, "head_channels": [8, 16, 32, 64],
}

# Box-membership tolerance for the per-view volumes (§3), in cells: the box is built from
# the very points that are later tested against it, so a point exactly on a face must
# count as inside; 1e-4 of a cell absorbs the rounding of u = x/z, log z.
BOX_FACE_TOLERANCE_CELLS = 1e-4


# ----------------------------------------------------------------------------------------
# Network building blocks (DINOv2 / DA2 naming)
# ----------------------------------------------------------------------------------------


class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class Mlp(nn.Module):
    """fc1 -> exact-erf GELU -> fc2 (DINOv2 Mlp; also the ray/cost merge MLPs)."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU()  # approximate='none': the erf form (§0)
        self.fc2 = nn.Linear(hidden_features, out_features)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


def rope_2d(x: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """§5.4 2D RoPE, VGGT form. x: [B, heads, N, head_dim]; rows/cols: [N] positions that
    are already "patch row + 1" / "patch column + 1".

    head_dim is split in halves; the first half is rotated by the row position, the second
    by the column position. Within a half of size d_half, frequencies are
    100^(-2k/d_half) for k = 0..d_half/2-1 and the pairing is rotate-half: element m pairs
    with element m + d_half/2, both using frequency k = m.
    """
    hd = x.shape[-1]
    assert hd % 4 == 0, "head_dim must be a multiple of 4 for 2D RoPE"
    d_half = hd // 2
    k = torch.arange(d_half // 2, dtype=torch.float64)
    inv_freq = 100.0 ** (-2.0 * k / d_half)  # [d_half/2]

    def rope_1d(t: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        ang = pos.to(torch.float64)[:, None] * inv_freq[None, :]  # [N, d_half/2]
        ang = torch.cat([ang, ang], dim=-1)  # [N, d_half]
        cos = ang.cos().to(t.dtype)
        sin = ang.sin().to(t.dtype)
        t1, t2 = t[..., : d_half // 2], t[..., d_half // 2:]
        rot = torch.cat([-t2, t1], dim=-1)
        return t * cos + rot * sin

    y_part, x_part = x[..., :d_half], x[..., d_half:]
    return torch.cat([rope_1d(y_part, rows), rope_1d(x_part, cols)], dim=-1)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, qk_norm: bool):
        super().__init__()
        assert dim % heads == 0
        self.heads = heads
        self.head_dim = dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        if qk_norm:
            self.q_norm = nn.LayerNorm(self.head_dim, eps=1e-6)
            self.k_norm = nn.LayerNorm(self.head_dim, eps=1e-6)
        else:
            self.q_norm = None
            self.k_norm = None
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, rope_pos=None):
        b, n, c = x.shape
        # qkv rows are ordered q, k, v; inside each, head-major (DINOv2 / VGGT layout).
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # [b, heads, n, hd]
        if self.q_norm is not None:
            q = self.q_norm(q)
            k = self.k_norm(k)
        if rope_pos is not None:
            rows, cols = rope_pos
            q = rope_2d(q, rows, cols)
            k = rope_2d(k, rows, cols)
        out = F.scaled_dot_product_attention(q, k, v)  # scale head_dim^-0.5
        out = out.transpose(1, 2).reshape(b, n, c)
        return self.proj(out)


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale (DINOv2 block; with qk_norm the VGGT /
    trunk block)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, qk_norm: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads, qk_norm)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, dim * mlp_ratio, dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x, rope_pos=None):
        x = x + self.ls1(self.attn(self.norm1(x), rope_pos))
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return x


class PatchEmbed(nn.Module):
    def __init__(self, in_ch: int, dim: int, patch: int):
        super().__init__()
        self.proj = nn.Conv2d(in_ch, dim, kernel_size=patch, stride=patch)

    def forward(self, x):  # [V, in, H, W] -> [V, N, dim], N row-major over the patch grid
        return self.proj(x).flatten(2).transpose(1, 2)


class Encoder(nn.Module):
    """§5.1: DA2 ViT (DINOv2 without registers)."""

    def __init__(self, cfg):
        super().__init__()
        c, p = cfg["dim"], cfg["pos_grid"]
        self.patch = cfg["patch"]
        self.pos_grid = p
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + p * p, c))
        self.mask_token = nn.Parameter(torch.zeros(1, c))  # unused (§6)
        self.patch_embed = PatchEmbed(3, c, cfg["patch"])
        self.blocks = nn.ModuleList(
            [Block(c, cfg["heads"], cfg["mlp_ratio"], qk_norm=False)
             for _ in range(cfg["encoder_depth"])]
        )
        self.norm = nn.LayerNorm(c, eps=1e-6)

    def interpolate_pos_embed(self, h: int, w: int) -> torch.Tensor:
        p = self.pos_grid
        if h == p and w == p:
            return self.pos_embed
        c = self.pos_embed.shape[-1]
        cls_pos = self.pos_embed[:, :1]
        grid = self.pos_embed[:, 1:].reshape(1, p, p, c).permute(0, 3, 1, 2)
        # DA2 / DINOv2: scale factors ((h+0.1)/P, (w+0.1)/P), scale_factor semantics
        # (source coordinate (i+0.5)/sf - 0.5), bicubic a=-0.75, no antialias.
        grid = F.interpolate(
            grid, scale_factor=((h + 0.1) / p, (w + 0.1) / p), mode="bicubic",
            align_corners=False, antialias=False,
        )
        assert grid.shape[-2:] == (h, w), grid.shape
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, c)
        return torch.cat([cls_pos, grid], dim=1)

    def forward(self, images_norm):  # [V,3,H,W] normalised -> [V,N,C]
        v, _, hh, ww = images_norm.shape
        h, w = hh // self.patch, ww // self.patch
        x = self.patch_embed(images_norm)
        x = torch.cat([self.cls_token.expand(v, -1, -1), x], dim=1)
        x = x + self.interpolate_pos_embed(h, w)
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        return x[:, 1:]


class Matcher(nn.Module):
    """§3: torchvision resnet18 stem + layer1 (eval-mode BatchNorm)."""

    def __init__(self):
        super().__init__()
        r = torchvision.models.resnet18(weights=None)
        self.conv1 = r.conv1
        self.bn1 = r.bn1
        self.relu = r.relu
        self.maxpool = r.maxpool
        self.layer1 = r.layer1

    def forward(self, images_norm):
        x = self.maxpool(self.relu(self.bn1(self.conv1(images_norm))))
        return self.layer1(x)


class Trunk(nn.Module):
    """§5.4: one frame block (RoPE) and one global block, looped `steps` times."""

    def __init__(self, cfg):
        super().__init__()
        c = cfg["dim"]
        self.steps = cfg["steps"]
        self.frame = Block(c, cfg["heads"], cfg["mlp_ratio"], qk_norm=True)
        # `global` is a Python keyword; register it under that name for the §6 keys.
        self.add_module("global", Block(c, cfg["heads"], cfg["mlp_ratio"], qk_norm=True))

    @property
    def global_block(self) -> Block:
        return getattr(self, "global")

    def forward(self, x, h: int, w: int):
        v, n, c = x.shape
        assert n == h * w
        idx = torch.arange(n)
        rope_pos = (idx // w + 1, idx % w + 1)  # patch row + 1, patch column + 1
        outs = []
        for _ in range(self.steps):
            f = self.frame(x, rope_pos)  # attends within each view
            g = self.global_block(f.reshape(1, v * n, c)).reshape(v, n, c)  # over all V*N
            outs.append(torch.cat([f, g], dim=-1))
            x = g
        return outs


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, 1, 1, bias=True)
        self.conv2 = nn.Conv2d(features, features, 3, 1, 1, bias=True)

    def forward(self, x):
        out = self.conv1(F.relu(x))
        out = self.conv2(F.relu(out))
        return out + x


class FusionBlock(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1, 1, 0, bias=True)
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x, skip=None, size=None):
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class Scratch(nn.Module):
    def __init__(self, in_channels, features: int):
        super().__init__()
        for i, ch in enumerate(in_channels):
            setattr(self, f"layer{i + 1}_rn", nn.Conv2d(ch, features, 3, 1, 1, bias=False))
        for i in range(4):
            setattr(self, f"refinenet{i + 1}", FusionBlock(features))


class Head(nn.Module):
    """§5.5: DA2-style DPT head with a pixel-shuffle output (VGGT-Omega)."""

    def __init__(self, cfg):
        super().__init__()
        cin = 2 * cfg["dim"]
        oc = cfg["head_channels"]
        feat = cfg["head_features"]
        self.norm = nn.LayerNorm(cin, eps=1e-5)
        self.projects = nn.ModuleList([nn.Conv2d(cin, o, 1, 1, 0) for o in oc])
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4, padding=0),
            nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2, padding=0),
            nn.Identity(),
            nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = Scratch(oc, feat)
        self.proj = nn.Conv2d(feat, 5 * 16, 1, 1, 0)

    def forward(self, feats, h: int, w: int, hh: int, ww: int):
        layers = []
        for i, x in enumerate(feats):  # [V, N, 2C]
            x = self.norm(x)
            x = x.permute(0, 2, 1).reshape(x.shape[0], x.shape[-1], h, w)
            x = self.projects[i](x)
            x = self.resize_layers[i](x)
            layers.append(x)
        s = self.scratch
        l1, l2, l3, l4 = (s.layer1_rn(layers[0]), s.layer2_rn(layers[1]),
                          s.layer3_rn(layers[2]), s.layer4_rn(layers[3]))
        p4 = s.refinenet4(l4, None, size=l3.shape[2:])  # no skip, only resConfUnit2
        p3 = s.refinenet3(p4, l3, size=l2.shape[2:])
        p2 = s.refinenet2(p3, l2, size=l1.shape[2:])
        p1 = s.refinenet1(p2, l1, size=(hh // 4, ww // 4))
        return F.pixel_shuffle(self.proj(p1), 4)  # [V, 5, H, W]


class S2SMVS(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        assert tuple(cfg.keys()) == CONFIG_KEYS, cfg.keys()
        self.cfg = dict(cfg)
        c, p, t = cfg["dim"], cfg["patch"], cfg["hypotheses"]
        self.encoder = Encoder(cfg)
        self.matcher = Matcher()
        self.ray_embed = PatchEmbed(6, c, p)
        self.ray_merge = Mlp(2 * c, c, c)
        self.cost_embed = PatchEmbed(t, c, 2)
        self.cost_merge = Mlp(2 * c, c, c)
        self.trunk = Trunk(cfg)
        self.head = Head(cfg)

    def forward(self, images, K, R, t, user_range=None, ablation: str = "none",
                sampler: str = "formula"):
        """The module-level `forward` (so that DistributedDataParallel can wrap the model)."""
        return forward(self, images, K, R, t, user_range, ablation, sampler)


# ----------------------------------------------------------------------------------------
# Geometry (§0-§3), float64
# ----------------------------------------------------------------------------------------


def rebase_to_view0(R: torch.Tensor, t: torch.Tensor):
    """§0: re-express world-to-camera poses so that view 0 has R = I, t = 0.
    X' = R0 X + t0  =>  x_i = R_i R0^T X' + (t_i - R_i R0^T t0)."""
    R0, t0 = R[0], t[0]
    Rn = R @ R0.T
    tn = t - (Rn @ t0[:, None])[..., 0]
    # View 0 exactly (I, 0) as §0 states, also when R0 is only orthonormal to input
    # rounding (F32 cameras: R0 R0^T - I ~ 1e-8).
    Rn[0] = torch.eye(3, dtype=R.dtype)
    tn[0] = 0.0
    return Rn, tn


def camera_centres(R, t):
    return -(R.transpose(1, 2) @ t[..., None])[..., 0]  # c = -R^T t


def depth_range(centres: torch.Tensor, K: torch.Tensor, width: int):
    """§1 MVSAnywhere heuristic anchored on view 0. Returns (d_min, d_max, scene_scale)."""
    if centres.shape[0] < 2:
        raise ValueError("no baseline: fewer than 2 views")
    b = (centres[1:] - centres[0]).norm(dim=-1)
    s = b.mean()
    if bool((b < 1e-9 * s).all()) or float(s) == 0.0:
        raise ValueError("no baseline")
    fx0 = K[0, 0, 0]
    return b.min() * fx0 / width, b.max() * fx0 / (0.01 * width), s


def hypotheses(d_min, d_max, T: int):
    j = torch.arange(T, dtype=torch.float64)
    return torch.exp(torch.log(d_min) + torch.log(d_max / d_min) * j / (T - 1))


def pixel_directions(K, R, xs, ys):
    """d = R^T K^-1 (x, y, 1) for continuous image coordinates xs [w], ys [h] (same for all
    views). Returns [V, h, w, 3]; camera-frame z of d is 1."""
    fx, fy = K[:, 0, 0], K[:, 1, 1]
    cx, cy = K[:, 0, 2], K[:, 1, 2]
    v = K.shape[0]
    X = (xs[None, None, :] - cx[:, None, None]) / fx[:, None, None]  # [V,1,w]
    Y = (ys[None, :, None] - cy[:, None, None]) / fy[:, None, None]  # [V,h,1]
    X = X.expand(v, ys.shape[0], xs.shape[0])
    Y = Y.expand(v, ys.shape[0], xs.shape[0])
    cam = torch.stack([X, Y, torch.ones_like(X)], dim=-1)  # [V,h,w,3]
    return torch.einsum("vji,vhwj->vhwi", R, cam)  # R^T cam


def ray_map(K, R, centres, scale, H: int, W: int):
    """§2: [V,6,H,W] = (c_i/s, R_i^T K_i^-1 (x+0.5, y+0.5, 1))."""
    xs = torch.arange(W, dtype=torch.float64) + 0.5
    ys = torch.arange(H, dtype=torch.float64) + 0.5
    d = pixel_directions(K, R, xs, ys)  # [V,H,W,3]
    o = (centres / scale)[:, None, None, :].expand_as(d)
    return torch.cat([o, d], dim=-1).permute(0, 3, 1, 2).contiguous(), d


def bilinear_clamped(feat: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor):
    """Sample feat [C, h, w] at continuous feature indices (fx, fy) (any shape), bilinear with
    taps clamped to the border. Returns [..., C]."""
    _, h, w = feat.shape
    x0 = torch.floor(fx)
    y0 = torch.floor(fy)
    ax = fx - x0
    ay = fy - y0
    x0 = x0.long()
    y0 = y0.long()
    x1 = (x0 + 1).clamp(0, w - 1)
    y1 = (y0 + 1).clamp(0, h - 1)
    x0 = x0.clamp(0, w - 1)
    y0 = y0.clamp(0, h - 1)
    f = feat.permute(1, 2, 0)  # [h, w, C]
    ax = ax[..., None]
    ay = ay[..., None]
    return ((1 - ay) * ((1 - ax) * f[y0, x0] + ax * f[y0, x1])
            + ay * ((1 - ax) * f[y1, x0] + ax * f[y1, x1]))


def trilinear_clamped(vol: torch.Tensor, iu, iv, iz):
    """Sample vol [Gz, Gv, Gu] at continuous indices, trilinear with taps clamped."""
    gz, gv, gu = vol.shape

    def taps(i, n):
        i0 = torch.floor(i)
        a = i - i0
        i0 = i0.long()
        return i0.clamp(0, n - 1), (i0 + 1).clamp(0, n - 1), a

    u0, u1, au = taps(iu, gu)
    v0, v1, av = taps(iv, gv)
    z0, z1, az = taps(iz, gz)
    out = torch.zeros_like(iu)
    for zi, wz in ((z0, 1 - az), (z1, az)):
        for vi, wv in ((v0, 1 - av), (v1, av)):
            for ui, wu in ((u0, 1 - au), (u1, au)):
                out = out + wz * wv * wu * vol[zi, vi, ui]
    return out


@dataclass
class CostVolume:
    lo: torch.Tensor  # [3] (u, v, log z)
    hi: torch.Tensor
    cells: tuple  # (G_u, G_v, G_z)
    volume: torch.Tensor  # [G_z, G_v, G_u] float64
    seeing: torch.Tensor  # [G_z, G_v, G_u] number of seeing views


def frustum_box(K, R, centres, hyps, d_min, H: int, W: int):
    """§3 frustum box over every view's stride-4 centres x every hypothesis."""
    xs = 4.0 * torch.arange(W // 4, dtype=torch.float64) + 2.0
    ys = 4.0 * torch.arange(H // 4, dtype=torch.float64) + 2.0
    d = pixel_directions(K, R, xs, ys)  # [V,h4,w4,3]
    P = centres[:, None, None, None, :] + hyps[None, :, None, None, None] * d[:, None]
    z = P[..., 2]
    keep = z > 0.05 * d_min
    zk = z[keep]
    u = (P[..., 0][keep] / zk).clamp(-3.0, 3.0)
    v = (P[..., 1][keep] / zk).clamp(-3.0, 3.0)
    lz = torch.log(zk)
    lo = torch.stack([u.min(), v.min(), lz.min()])
    hi = torch.stack([u.max(), v.max(), lz.max()])
    return lo, hi


def grid_cells(lo, hi, K, H: int, W: int, T: int):
    fx0, fy0 = float(K[0, 0, 0]), float(K[0, 1, 1])
    gu = int(min(max(math.ceil(float(hi[0] - lo[0]) * fx0 / 4.0), 1), 2 * W // 4))
    gv = int(min(max(math.ceil(float(hi[1] - lo[1]) * fy0 / 4.0), 1), 2 * H // 4))
    return gu, gv, T


def cell_centres(lo, hi, n):
    return lo + (torch.arange(n, dtype=torch.float64) + 0.5) * (hi - lo) / n


def global_cost_volume(K, R, t, centres, hyps, d_min, feats, H: int, W: int,
                       sampler: str = "formula") -> CostVolume:
    """§3: box, grid and the one-pass visibility-aware cost at cell centres.
    feats: [V, C, H/4, W/4] (already L2-normalised). sampler "formula" samples the features
    by `bilinear_clamped` in feats' dtype (float64 for the fixtures); "grid_sample" uses
    PyTorch's `grid_sample` (align_corners=False, border padding: the same taps, checked
    equal by make_fixtures.py) in float32, which the trainer uses for speed."""
    T = hyps.shape[0]
    lo, hi = frustum_box(K, R, centres, hyps, d_min, H, W)
    gu, gv, gz = grid_cells(lo, hi, K, H, W, T)
    cu = cell_centres(lo[0], hi[0], gu)
    cv = cell_centres(lo[1], hi[1], gv)
    cz = torch.exp(cell_centres(lo[2], hi[2], gz))
    Z, Vv, U = torch.meshgrid(cz, cv, cu, indexing="ij")  # [gz, gv, gu]
    p = torch.stack([U * Z, Vv * Z, Z], dim=-1)
    x = torch.einsum("vij,zyxj->vzyxi", R, p) + t[:, None, None, None, :]  # [V, gz, gv, gu, 3]
    xz = x[..., 2]
    front = xz > 0
    safe_z = torch.where(front, xz, torch.ones_like(xz))
    xi = K[:, 0, 0, None, None, None] * x[..., 0] / safe_z + K[:, 0, 2, None, None, None]
    yi = K[:, 1, 1, None, None, None] * x[..., 1] / safe_z + K[:, 1, 2, None, None, None]
    sees = front & (xi >= 0) & (xi <= W) & (yi >= 0) & (yi <= H)
    xi = torch.where(sees, xi, torch.zeros_like(xi))
    yi = torch.where(sees, yi, torch.zeros_like(yi))
    if sampler == "grid_sample":
        # Normalised x = (2·index + 1)/w4 − 1 with index = x/4 − 0.5, i.e. 2x/W − 1.
        grid = torch.stack([2.0 * xi / W - 1.0, 2.0 * yi / H - 1.0], dim=-1)
        grid = grid.reshape(K.shape[0], -1, 1, 2).to(torch.float32)
        f = F.grid_sample(feats.to(torch.float32), grid, mode="bilinear", padding_mode="border",
                          align_corners=False)[..., 0]  # [V, C, cells]
        f = f * sees.reshape(K.shape[0], 1, -1)
        S = f.sum(0)
        Q = (f * f).sum((0, 1))
        n = sees.reshape(K.shape[0], -1).sum(0).to(torch.float32)
        denom = torch.where(n >= 2, n * (n - 1), torch.ones_like(n))
        c = torch.where(n >= 2, ((S * S).sum(0) - Q) / denom, torch.zeros_like(n))
        c = c.reshape(gz, gv, gu).to(torch.float64)
        return CostVolume(lo, hi, (gu, gv, gz), c, n.reshape(gz, gv, gu).to(torch.float64))
    nf = feats.shape[1]
    S = torch.zeros(gz, gv, gu, nf, dtype=feats.dtype)
    Q = torch.zeros(gz, gv, gu, dtype=feats.dtype)
    n = torch.zeros(gz, gv, gu, dtype=torch.float64)
    for i in range(K.shape[0]):
        f = bilinear_clamped(feats[i], xi[i] / 4.0 - 0.5, yi[i] / 4.0 - 0.5)
        f = f * sees[i][..., None]
        S += f
        Q += (f * f).sum(-1)
        n += sees[i].to(torch.float64)
    denom = torch.where(n >= 2, n * (n - 1), torch.ones_like(n))
    c = torch.where(n >= 2, ((S * S).sum(-1) - Q) / denom, torch.zeros_like(n))
    return CostVolume(lo, hi, (gu, gv, gz), c, n)


def per_view_volumes(K, R, centres, hyps, cv: CostVolume, hc: int, wc: int, H: int, W: int):
    """§3 per-view volumes [V, T, hc, wc] by trilinear sampling of the global grid.
    Returns (volumes, inside_mask, margin) where margin is the distance (in cells) of each
    sample to the nearest box face (negative = outside), for tolerance analysis."""
    xs = (torch.arange(wc, dtype=torch.float64) + 0.5) * W / wc
    ys = (torch.arange(hc, dtype=torch.float64) + 0.5) * H / hc
    d = pixel_directions(K, R, xs, ys)  # [V,hc,wc,3]
    P = centres[:, None, None, None, :] + hyps[None, :, None, None, None] * d[:, None]
    z = P[..., 2]
    pos = z > 0
    safe_z = torch.where(pos, z, torch.ones_like(z))
    q = torch.stack([P[..., 0] / safe_z, P[..., 1] / safe_z, torch.log(safe_z)], dim=-1)
    gu, gv, gz = cv.cells
    g = torch.tensor([gu, gv, gz], dtype=torch.float64)
    cell = (cv.hi - cv.lo) / g
    rel = (q - cv.lo) / cell  # position in cells from lo
    margin = torch.minimum(rel, g - rel).min(dim=-1).values  # cells inside the box
    inside = pos & (margin >= -BOX_FACE_TOLERANCE_CELLS)
    idx = rel - 0.5
    vals = trilinear_clamped(cv.volume, idx[..., 0], idx[..., 1], idx[..., 2])
    vals = torch.where(inside, vals, torch.zeros_like(vals))
    margin = torch.where(pos, margin, torch.full_like(margin, -1e9))
    return vals, inside, margin


# ----------------------------------------------------------------------------------------
# Full forward (§0-§5.6)
# ----------------------------------------------------------------------------------------


def normalise_images(images):
    mean = torch.tensor(IMAGE_MEAN, dtype=images.dtype)[None, :, None, None]
    std = torch.tensor(IMAGE_STD, dtype=images.dtype)[None, :, None, None]
    return (images - mean) / std


# Ablations of the paper's Table 2 (MODEL.md terms): the model keeps every §6 tensor,
# and the forward leaves one prior out. Without the ray map (§2, §5.2) the encoder tokens
# go straight to the cost merge; without the global cost volume (§3, §5.3) the matcher,
# the cost volume and the cost merge are skipped and the ray-merged tokens enter the
# trunk. A file trained so is not what the engine runs (the engine always applies both),
# so such weights are evaluated with this forward.
ABLATIONS = ("none", "no_ray_map", "no_cost_volume")


def forward(model: S2SMVS, images, K, R, t, user_range=None, ablation: str = "none",
            sampler: str = "formula"):
    """The network on one sample, differentiable in the weights. images [V,3,H,W] RGB in
    [0,1]; K, R [V,3,3]; t [V,3] world-to-camera (not rebased). Returns a dict of every
    intermediate listed in the fixture spec (`run` is this without gradients); `sampler`
    is `global_cost_volume`'s."""
    assert ablation in ABLATIONS, ablation
    cfg = model.cfg
    V, _, H, W = images.shape
    assert H % 28 == 0 and W % 28 == 0
    p = cfg["patch"]
    h, w = H // p, W // p
    T = cfg["hypotheses"]

    K = K.to(torch.float64)
    Rr, tr = rebase_to_view0(R.to(torch.float64), t.to(torch.float64))
    c = camera_centres(Rr, tr)
    d_min, d_max, scale = depth_range(c, K, W)
    if user_range is not None:
        d_min = torch.tensor(user_range[0], dtype=torch.float64)
        d_max = torch.tensor(user_range[1], dtype=torch.float64)
    hyps = hypotheses(d_min, d_max, T)
    rays64, dirs = ray_map(K, Rr, c, scale, H, W)

    img = normalise_images(images.to(torch.float32))
    out = {}
    # §5.1-5.3
    enc = model.encoder(img)
    x = enc
    if ablation != "no_ray_map":
        r = model.ray_embed(rays64.to(torch.float32))
        x = model.ray_merge(torch.cat([x, r], dim=-1))
    if ablation != "no_cost_volume":
        # §3 matching features, L2-normalised over channels (zero stays zero).
        fm = model.matcher(img)
        norm = fm.norm(dim=1, keepdim=True)
        fm = torch.where(norm > 0, fm / torch.where(norm > 0, norm, torch.ones_like(norm)),
                         torch.zeros_like(fm))
        cv = global_cost_volume(K, Rr, tr, c, hyps, d_min, fm.to(torch.float64), H, W, sampler)
        hc, wc = 2 * H // p, 2 * W // p
        vols64, inside, margin = per_view_volumes(K, Rr, c, hyps, cv, hc, wc, H, W)
        ct = model.cost_embed(vols64.to(torch.float32))
        x = model.cost_merge(torch.cat([x, ct], dim=-1))
        out.update({
            "matcher_features": fm,
            "frustum_lo": cv.lo, "frustum_hi": cv.hi,
            "grid_cells": torch.tensor(cv.cells, dtype=torch.float64),
            "global_volume": cv.volume, "global_seeing": cv.seeing,
            "view_volumes": vols64, "view_inside": inside, "view_margin": margin,
        })
    merged = x
    # §5.4
    steps = model.trunk(x, h, w)
    # §5.5
    raw = model.head([steps[s - 1] for s in cfg["head_steps"]], h, w, H, W)
    # §5.6
    raw64 = raw.to(torch.float64)
    depth = torch.exp(torch.log(d_min) + torch.log(d_max / d_min) * torch.sigmoid(raw64[:, 0]))
    points = c[:, None, None, :] + depth[..., None] * dirs
    points_head = raw64[:, 1:4].permute(0, 2, 3, 1)
    conf = 1.0 + torch.exp(raw64[:, 4])

    out.update({
        "K": K, "R_rebased": Rr, "t_rebased": tr, "centres": c, "scale": scale,
        "depth_range": torch.stack([d_min, d_max]),
        "hypotheses": hyps,
        "ray_map": rays64, "directions": dirs,
        "encoder_tokens": enc, "merged_tokens": merged,
        "trunk_steps": steps,
        "head_raw": raw,
        "depth": depth, "points": points, "points_head": points_head, "confidence": conf,
    })
    return out


@torch.no_grad()
def run(model: S2SMVS, images, K, R, t, user_range=None, ablation: str = "none",
        sampler: str = "formula"):
    """`forward` in eval mode without gradients (what the fixtures record)."""
    model.eval()
    return forward(model, images, K, R, t, user_range, ablation, sampler)


def expected_weight_names(cfg, encoder_prefix="encoder."):
    """The §6 name list, written directly from MODEL.md (independent of the module tree),
    with shapes. Returns {name: shape}. num_batches_tracked entries (accepted, ignored)
    are not part of the list; callers add them when checking a torch-style file."""
    c, p, ps, T = cfg["dim"], cfg["pos_grid"], cfg["patch"], cfg["hypotheses"]
    hd = c // cfg["heads"]
    m = cfg["mlp_ratio"] * c
    oc, feat = cfg["head_channels"], cfg["head_features"]
    n = {}
    e = encoder_prefix
    n[e + "cls_token"] = (1, 1, c)
    n[e + "pos_embed"] = (1, 1 + p * p, c)
    n[e + "mask_token"] = (1, c)
    n[e + "patch_embed.proj.weight"] = (c, 3, ps, ps)
    n[e + "patch_embed.proj.bias"] = (c,)

    def ln(name, dim):
        n[name + ".weight"] = (dim,)
        n[name + ".bias"] = (dim,)

    def lin(name, i, o):
        n[name + ".weight"] = (o, i)
        n[name + ".bias"] = (o,)

    def block(b, qk):
        ln(b + "norm1", c)
        lin(b + "attn.qkv", c, 3 * c)
        if qk:
            ln(b + "attn.q_norm", hd)
            ln(b + "attn.k_norm", hd)
        lin(b + "attn.proj", c, c)
        n[b + "ls1.gamma"] = (c,)
        ln(b + "norm2", c)
        lin(b + "mlp.fc1", c, m)
        lin(b + "mlp.fc2", m, c)
        n[b + "ls2.gamma"] = (c,)

    for i in range(cfg["encoder_depth"]):
        block(f"{e}blocks.{i}.", False)
    ln(e + "norm", c)

    def bn(name, ch):
        for s in ("weight", "bias", "running_mean", "running_var"):
            n[f"{name}.{s}"] = (ch,)

    n["matcher.conv1.weight"] = (64, 3, 7, 7)
    bn("matcher.bn1", 64)
    for b in (0, 1):
        for k in (1, 2):
            n[f"matcher.layer1.{b}.conv{k}.weight"] = (64, 64, 3, 3)
            bn(f"matcher.layer1.{b}.bn{k}", 64)

    n["ray_embed.proj.weight"] = (c, 6, ps, ps)
    n["ray_embed.proj.bias"] = (c,)
    lin("ray_merge.fc1", 2 * c, c)
    lin("ray_merge.fc2", c, c)
    n["cost_embed.proj.weight"] = (c, T, 2, 2)
    n["cost_embed.proj.bias"] = (c,)
    lin("cost_merge.fc1", 2 * c, c)
    lin("cost_merge.fc2", c, c)
    block("trunk.frame.", True)
    block("trunk.global.", True)

    ln("head.norm", 2 * c)
    for i, o in enumerate(oc):
        n[f"head.projects.{i}.weight"] = (o, 2 * c, 1, 1)
        n[f"head.projects.{i}.bias"] = (o,)
    n["head.resize_layers.0.weight"] = (oc[0], oc[0], 4, 4)  # ConvT [in, out, kh, kw]
    n["head.resize_layers.0.bias"] = (oc[0],)
    n["head.resize_layers.1.weight"] = (oc[1], oc[1], 2, 2)
    n["head.resize_layers.1.bias"] = (oc[1],)
    n["head.resize_layers.3.weight"] = (oc[3], oc[3], 3, 3)
    n["head.resize_layers.3.bias"] = (oc[3],)
    for i, o in enumerate(oc):
        n[f"head.scratch.layer{i + 1}_rn.weight"] = (feat, o, 3, 3)
    for r in range(1, 5):
        for u in (1, 2):
            for k in (1, 2):
                n[f"head.scratch.refinenet{r}.resConfUnit{u}.conv{k}.weight"] = (feat, feat, 3, 3)
                n[f"head.scratch.refinenet{r}.resConfUnit{u}.conv{k}.bias"] = (feat,)
        n[f"head.scratch.refinenet{r}.out_conv.weight"] = (feat, feat, 1, 1)
        n[f"head.scratch.refinenet{r}.out_conv.bias"] = (feat,)
    n["head.proj.weight"] = (80, feat, 1, 1)
    n["head.proj.bias"] = (80,)
    return n


BN_NAMES = ("matcher.bn1", "matcher.layer1.0.bn1", "matcher.layer1.0.bn2",
            "matcher.layer1.1.bn1", "matcher.layer1.1.bn2")
