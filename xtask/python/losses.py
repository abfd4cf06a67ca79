"""The training loss of S2S-MVS (paper §3.4 "Training Loss"), in MODEL.md terms.

    L = L_depth + L_pmap + L_normal

Readings of what the paper leaves open (the issue's wording; MODEL.md §5.6 names):
- Depth: D̂ = exp(log d_min + log(d_max/d_min)·σ(x)) with x the head's channel 0 and
  [d_min, d_max] the §1 range of the sample (the cost volume's hypothesis bounds d_1, d_T).
  The loss compares log D̂ = log d_min + log(d_max/d_min)·σ(x) directly (no exp/log round
  trip).
- Σ is the §5.6 confidence, Σ = 1 + exp(u) from channel 4, one map for both regression
  terms (the paper shares it). Σ ≥ 1, so −α·log Σ ≤ 0 and each term is bounded below:
  for a pixel with error e the minimum over Σ is at Σ = max(1, α/e).
- L_depth = mean over valid pixels of Σ·|log D̂ − log D_gt| − α·log Σ.
- L_pmap uses `points_head` (channels 1-3), the network's own point map, which §5.6
  defines in units of the scene's mean point distance; `points` = c_i + D̂·d is a function
  of D̂ alone and would repeat L_depth. L_pmap = mean over valid pixels of
  Σ·‖P̂_head − P_gt/s‖ − α·log Σ, P_gt = c_i + D_gt·d in view 0's frame (§0, §2's d),
  s = mean ‖P_gt‖ over the sample's valid pixels (all its views). Each regression term
  carries its own −α·log Σ, as the paper writes them.
- L_normal: camera-frame points X = D·K⁻¹(x+0.5, y+0.5, 1) (§0), central differences
  t_x = X[y, x+1] − X[y, x−1], t_y = X[y+1, x] − X[y−1, x], N = (t_x × t_y)/‖·‖, the same
  formula on D̂ and on D_gt. The mask M keeps pixels with all five of centre, left, right,
  up and down valid in the ground truth (so not on the image border, not beside invalid
  depth). L_normal = Σ M·(1 − N̂·N) / Σ M (0 when M is empty).
- Valid ground truth: finite and > 0. Invalid pixels take part in no term (means are over
  valid pixels only), and all views of a sample count alike (means pool their pixels).
- α = 0.2. A batch's loss is the mean of its samples' losses.
"""

from __future__ import annotations

import torch

ALPHA = 0.2


def valid_mask(depth_gt: torch.Tensor) -> torch.Tensor:
    return torch.isfinite(depth_gt) & (depth_gt > 0)


def log_depth(x: torch.Tensor, d_min: torch.Tensor, d_max: torch.Tensor) -> torch.Tensor:
    """log D̂ of the head's depth logits x (any shape)."""
    return torch.log(d_min) + torch.log(d_max / d_min) * torch.sigmoid(x)


def confidence(u: torch.Tensor) -> torch.Tensor:
    """Σ = 1 + exp(u) (MODEL.md §5.6)."""
    return 1.0 + torch.exp(u)


def depth_loss(log_pred, sigma, depth_gt, valid, alpha: float = ALPHA):
    safe_gt = torch.where(valid, depth_gt, torch.ones_like(depth_gt))
    per_pixel = sigma * (log_pred - torch.log(safe_gt)).abs() - alpha * torch.log(sigma)
    return per_pixel[valid].mean()


def gt_points(depth_gt, directions, centres, valid):
    """Ground-truth world points c_i + D_gt·d, [V,H,W,3]; 0 where invalid."""
    d = torch.where(valid, depth_gt, torch.zeros_like(depth_gt))
    return centres[:, None, None, :] + d[..., None] * directions


def pmap_loss(points_head, sigma, points_gt, valid, alpha: float = ALPHA):
    p = points_gt[valid]
    s = torch.linalg.vector_norm(p, dim=-1).mean()
    err = torch.linalg.vector_norm(points_head[valid] - p / s, dim=-1)
    return (sigma[valid] * err - alpha * torch.log(sigma[valid])).mean()


def camera_points(depth, K):
    """X = D·K⁻¹(x+0.5, y+0.5, 1) in each view's camera frame: [V,H,W,3]."""
    v, h, w = depth.shape
    xs = torch.arange(w, dtype=depth.dtype) + 0.5
    ys = torch.arange(h, dtype=depth.dtype) + 0.5
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    X = (xs[None, None, :] - cx) / fx * depth
    Y = (ys[None, :, None] - cy) / fy * depth
    return torch.stack([X, Y, depth], dim=-1)


def normals(points):
    """Unit normals of the interior pixels [V,H-2,W-2,3] by central differences."""
    tx = points[:, 1:-1, 2:] - points[:, 1:-1, :-2]
    ty = points[:, 2:, 1:-1] - points[:, :-2, 1:-1]
    n = torch.linalg.cross(tx, ty, dim=-1)
    return n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(1e-12)


def normal_mask(valid):
    """Interior pixels whose centre and four neighbours have valid ground truth."""
    return (valid[:, 1:-1, 1:-1] & valid[:, 1:-1, 2:] & valid[:, 1:-1, :-2]
            & valid[:, 2:, 1:-1] & valid[:, :-2, 1:-1])


def normal_loss(depth_pred, depth_gt, K, valid):
    mask = normal_mask(valid)
    if not bool(mask.any()):
        return depth_pred.sum() * 0.0
    safe_gt = torch.where(valid, depth_gt, torch.ones_like(depth_gt))
    n_pred = normals(camera_points(depth_pred, K))
    n_gt = normals(camera_points(safe_gt, K))
    return (1.0 - (n_pred * n_gt).sum(-1))[mask].mean()


def s2smvs_loss(out: dict, depth_gt: torch.Tensor, alpha: float = ALPHA) -> dict:
    """The three terms and their sum for one sample. `out` is `s2smvs_torch.forward`'s
    output; depth_gt [V,H,W] (0 or non-finite = invalid). Computed in float64."""
    depth_gt = depth_gt.to(torch.float64)
    valid = valid_mask(depth_gt)
    if not bool(valid.any()):
        raise ValueError("a training sample has no valid ground-truth depth")
    raw = out["head_raw"].to(torch.float64)
    d_min, d_max = out["depth_range"][0], out["depth_range"][1]
    log_pred = log_depth(raw[:, 0], d_min, d_max)
    sigma = confidence(raw[:, 4])
    l_depth = depth_loss(log_pred, sigma, depth_gt, valid, alpha)
    p_gt = gt_points(depth_gt, out["directions"], out["centres"], valid)
    l_pmap = pmap_loss(raw[:, 1:4].permute(0, 2, 3, 1), sigma, p_gt, valid, alpha)
    l_normal = normal_loss(torch.exp(log_pred), depth_gt, out["K"], valid)
    total = l_depth + l_pmap + l_normal
    return {"loss": total, "depth": l_depth, "pmap": l_pmap, "normal": l_normal}
