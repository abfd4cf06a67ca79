"""The loaders: our scene layout and BlendedMVS low-res, on tiny datasets written here."""

import os

import numpy as np
import pytest
import torch
from PIL import Image

import data
from conftest import plane_depth, render, rig, write_scene


def test_scene_layout_reads_cameras_images_and_depth(tmp_path):
    K, poses = write_scene(str(tmp_path / "s"), views=4)
    ds = data.MultiViewDataset([f"scenes:{tmp_path / 's'}"], 3, (56, 84))
    assert len(ds) == 4  # one sample per anchor view
    s = ds[0]
    assert s.images.shape == (3, 3, 56, 84) and s.depth.shape == (3, 56, 84)
    assert torch.allclose(s.K[0], torch.from_numpy(K))
    R0, t0 = poses[0]
    assert torch.allclose(s.R[0], torch.from_numpy(R0), atol=1e-12)
    # Nearest other views by camera centre, anchor first.
    centres = np.stack([-R.T @ t for R, t in poses])
    nearest = np.argsort(np.linalg.norm(centres - centres[0], axis=1))[1:3]
    for j, v in enumerate(nearest, start=1):
        assert torch.allclose(s.R[j], torch.from_numpy(poses[v][0]), atol=1e-12)
    want = np.load(tmp_path / "s" / "gt" / "view_000.npy")
    assert np.array_equal(s.depth[0].numpy(), want)
    png = np.asarray(Image.open(tmp_path / "s" / "images" / "view_000.png"), dtype=np.float32) / 255
    assert np.array_equal(s.images[0].permute(1, 2, 0).numpy(), png)


def test_resizing_keeps_the_geometry(tmp_path):
    """At another size (cover and crop) the loaded depth is the plane's depth under the
    loaded K at the new pixel centres, to within the nearest-neighbour step."""
    write_scene(str(tmp_path / "s"), views=3, h=84, w=112, invalid_corner=False)
    s = data.MultiViewDataset([str(tmp_path / "s")], 3, (56, 56))[0]
    for v in range(3):
        K, R, t = s.K[v].numpy(), s.R[v].numpy(), s.t[v].numpy()
        exact = plane_depth(K, R, t, 56, 56)
        assert np.abs(s.depth[v].numpy() / exact - 1).max() < 0.01
    # The crop keeps the centre: the principal point stays in the middle.
    assert abs(s.K[0, 0, 2].item() - 28.0) < 1e-9 and abs(s.K[0, 1, 2].item() - 28.0) < 1e-9


def write_blendedmvs(root, scan="5a3ca9cb270f0c0e3c4a0e1f", views=4, h=48, w=64):
    base = os.path.join(root, scan)
    for sub in ("cams", "blended_images", "rendered_depth_maps"):
        os.makedirs(os.path.join(base, sub), exist_ok=True)
    # COLMAP-convention K; BlendedMVS files hold it with pixel centres at integers.
    K = np.array([[50.0, 0, w / 2], [0, 52.0, h / 2], [0, 0, 1]])
    poses = rig(views)
    for i, (R, t) in enumerate(poses):
        rgb, z = render(K, R, t, h, w)
        z[0, :5] = 0.0  # no depth in the top row's start
        Image.fromarray(rgb).save(os.path.join(base, "blended_images", f"{i:08d}.jpg"), quality=95)
        Image.fromarray(rgb).save(os.path.join(base, "blended_images", f"{i:08d}_masked.jpg"))
        data.write_pfm(os.path.join(base, "rendered_depth_maps", f"{i:08d}.pfm"), z)
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = R, t
        Kf = K.copy()
        Kf[0, 2] -= 0.5
        Kf[1, 2] -= 0.5
        with open(os.path.join(base, "cams", f"{i:08d}_cam.txt"), "w") as f:
            f.write("extrinsic\n" + "\n".join(" ".join(f"{x:.12f}" for x in r) for r in E) + "\n\n")
            f.write("intrinsic\n" + "\n".join(" ".join(f"{x:.12f}" for x in r) for r in Kf) + "\n\n")
            f.write("3.0 0.01 192 4.92\n")
    with open(os.path.join(base, "cams", "pair.txt"), "w") as f:
        f.write(f"{views}\n")
        for i in range(views):
            src = [(i + k) % views for k in (2, 1, 3)][: views - 1]
            f.write(f"{i}\n{len(src)} " + " ".join(f"{s} {100 - 10 * k}.5" for k, s in enumerate(src)) + "\n")
    return K, poses


def test_pfm_round_trip_keeps_row_order(tmp_path):
    d = np.arange(12, dtype=np.float32).reshape(3, 4)
    data.write_pfm(str(tmp_path / "d.pfm"), d)
    assert np.array_equal(data.read_pfm(str(tmp_path / "d.pfm")), d)
    # Bottom row first on disk (the PFM rule), so the file's first value is d[2, 0].
    raw = open(tmp_path / "d.pfm", "rb").read()
    assert np.frombuffer(raw[-48:-44], "<f4")[0] == 8.0


def test_blendedmvs_layout(tmp_path):
    K, poses = write_blendedmvs(str(tmp_path))
    ds = data.MultiViewDataset([f"blendedmvs:{tmp_path}"], 3, (48, 64))
    assert len(ds) == 4  # one sample per reference view
    s = ds[1]
    assert s.name.endswith("#1")
    # Reference 1, then pair.txt's first two sources: 3 and 2.
    for j, v in enumerate((1, 3, 2)):
        assert torch.allclose(s.R[j], torch.from_numpy(poses[v][0]), atol=1e-9)
        assert torch.allclose(s.t[j], torch.from_numpy(poses[v][1]), atol=1e-9)
    # +0.5 back into MODEL.md §0's convention.
    assert torch.allclose(s.K[0], torch.from_numpy(K), atol=1e-9)
    _, z = render(K, *poses[1], 48, 64)
    z[0, :5] = 0
    assert np.allclose(s.depth[0].numpy(), z, rtol=1e-6)
    assert s.depth[0, 0, :5].abs().max() == 0
    assert s.images.shape == (3, 3, 48, 64)


def test_bad_inputs_name_the_file(tmp_path):
    write_scene(str(tmp_path / "s"))
    with open(tmp_path / "s" / "sparse" / "cameras.txt", "w") as f:
        f.write("1 OPENCV 84 56 50 50 42 28 0.1 0 0 0\n")
    with pytest.raises(data.DataError, match="cameras.txt.*OPENCV"):
        data.MultiViewDataset([str(tmp_path / "s")], 3, (56, 84))
    with pytest.raises(data.DataError, match="no scene folder"):
        data.scene_folder_specs(str(tmp_path / "s" / "images"), 3)
