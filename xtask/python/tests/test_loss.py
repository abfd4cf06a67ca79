"""Each loss term against a computation by hand (plain floats, not the module's code)."""

import math

import numpy as np
import torch

import losses
import s2smvs_torch as s2s
from conftest import write_scene

ALPHA = 0.2


def sig(x):
    return 1.0 / (1.0 + math.exp(-x))


def test_depth_term_by_hand():
    # One view of 1 x 3 pixels; the middle one has no ground truth.
    x = torch.tensor([[[0.3, 5.0, -1.2]]], dtype=torch.float64)
    u = torch.tensor([[[0.0, 9.0, -0.5]]], dtype=torch.float64)
    gt = torch.tensor([[[2.0, 0.0, 1.5]]], dtype=torch.float64)
    d_min, d_max = torch.tensor(0.5, dtype=torch.float64), torch.tensor(8.0, dtype=torch.float64)
    got = losses.depth_loss(losses.log_depth(x, d_min, d_max), losses.confidence(u), gt, losses.valid_mask(gt))
    want = 0.0
    for xi, ui, g in ((0.3, 0.0, 2.0), (-1.2, -0.5, 1.5)):
        log_d = math.log(0.5) + math.log(16.0) * sig(xi)
        s = 1 + math.exp(ui)
        want += s * abs(log_d - math.log(g)) - ALPHA * math.log(s)
    assert abs(float(got) - want / 2) < 1e-12


def test_pmap_term_by_hand():
    # Two valid pixels and one invalid; s = mean distance of the valid ground-truth points.
    gt = torch.tensor([[[1.0, 2.0, 2.0], [0.0, 0.0, 5.0], [9.0, 9.0, 9.0]]], dtype=torch.float64)[None]
    valid = torch.tensor([[[True, True, False]]])
    pred = torch.tensor([[[0.5, 0.5, 0.5], [0.0, 0.1, 1.25], [7.0, 7.0, 7.0]]], dtype=torch.float64)[None]
    sigma = torch.tensor([[[1.5, 3.0, 100.0]]], dtype=torch.float64)
    got = losses.pmap_loss(pred, sigma, gt, valid)
    s = (3.0 + 5.0) / 2
    e1 = math.dist((0.5, 0.5, 0.5), (1 / s, 2 / s, 2 / s))
    e2 = math.dist((0.0, 0.1, 1.25), (0.0, 0.0, 5 / s))
    want = ((1.5 * e1 - ALPHA * math.log(1.5)) + (3.0 * e2 - ALPHA * math.log(3.0))) / 2
    assert abs(float(got) - want) < 1e-12


def plane(K, n, k, h, w):
    """Camera-frame depth of the plane n·X = k."""
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    ray = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    return k / (ray @ n)


def test_normal_term_is_one_minus_the_cosine_between_planes():
    h, w = 7, 9
    K = np.array([[8.0, 0, 4.5], [0, 9.0, 3.5], [0, 0, 1]])
    theta = 0.4
    gt = plane(K, np.array([math.sin(theta), 0.0, math.cos(theta)]), 4.0, h, w)
    pred = plane(K, np.array([0.0, 0.0, 1.0]), 3.0, h, w)  # fronto-parallel
    gt[3, 4] = 0.0  # invalid: masks itself and its four neighbours
    t = lambda a: torch.from_numpy(a)[None]  # noqa: E731
    valid = losses.valid_mask(t(gt))
    mask = losses.normal_mask(valid)
    # Interior 5 x 7 = 35 pixels, less the invalid one and its 4 neighbours.
    assert int(mask.sum()) == 35 - 5
    got = losses.normal_loss(t(pred), t(gt), torch.from_numpy(K)[None], valid)
    # Central differences of points on a plane lie in it: the normals are the planes'.
    assert abs(float(got) - (1 - math.cos(theta))) < 1e-12
    # Normals of the ground truth, one pixel by hand.
    P = losses.camera_points(t(np.where(gt > 0, gt, 1.0)), torch.from_numpy(K)[None])[0].numpy()
    tx, ty = P[2, 3] - P[2, 1], P[3, 2] - P[1, 2]
    n = np.cross(tx, ty)
    n /= np.linalg.norm(n)
    assert np.allclose(losses.normals(torch.from_numpy(P)[None])[0, 1, 1].numpy(), n, atol=1e-12)
    assert np.allclose(n, [math.sin(theta), 0, math.cos(theta)], atol=1e-12)


def test_total_on_a_forward_is_the_sum_and_ignores_invalid_pixels(tmp_path):
    from data import MultiViewDataset
    write_scene(str(tmp_path / "s"))
    sample = MultiViewDataset([str(tmp_path / "s")], 3, (56, 84))[0]
    torch.manual_seed(0)
    model = s2s.S2SMVS(s2s.TINY_CONFIG).eval()
    out = s2s.forward(model, sample.images, sample.K, sample.R, sample.t, sampler="grid_sample")
    terms = losses.s2smvs_loss(out, sample.depth)
    total = terms["depth"] + terms["pmap"] + terms["normal"]
    assert abs(float((terms["loss"] - total).detach())) < 1e-12
    # The scene's invalid corner (depth 0) takes part in no term: its raw outputs get no
    # gradient, and any value there leaves the loss unchanged.
    raw = out["head_raw"]
    raw.retain_grad()
    terms["loss"].backward()
    assert sample.depth[0, 0, 0] == 0
    assert float(raw.grad[:, :, :3, :4].abs().max()) == 0.0
    assert float(raw.grad[:, :, 10:20, 10:20].abs().max()) > 0.0
    gt2 = sample.depth.clone()
    gt2[:, :3, :4] = -7.0  # still invalid
    assert float(losses.s2smvs_loss(out, gt2)["loss"].detach()) == float(terms["loss"].detach())
