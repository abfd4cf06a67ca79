"""The trainer: determinism, exact resumption, DDP through torchrun, export, initialisation."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
import torchvision
from safetensors import safe_open
from safetensors.torch import save_file

import s2smvs_torch as s2s
import train

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOT = os.path.dirname(os.path.dirname(HERE))
# A small §6 config so that a step takes well under a second on a free core.
MICRO = {"dim": 32, "heads": 2, "encoder_depth": 1, "mlp_ratio": 2, "patch": 14, "pos_grid": 4,
         "hypotheses": 8, "steps": 1, "head_steps": [1, 1, 1, 1], "head_features": 8,
         "head_channels": [8, 8, 16, 16]}


@pytest.fixture
def micro(tmp_path):
    path = tmp_path / "micro.json"
    path.write_text(json.dumps(MICRO))
    return str(path)


def args(scene_root, config, out, *extra):
    return ["--data", f"scenes:{scene_root}", "--config", config, "--size", "56x84", "--views", "3",
            "--batch", "2", "--steps", "4", "--lr", "1e-3", "--warmup", "1", "--seed", "3",
            "--threads", "1", "--checkpoint-every", "2", "--no-progress", "--out", str(out), *extra]


def checkpoint(run):
    return torch.load(os.path.join(run, "checkpoint.pt"), map_location="cpu", weights_only=False)


def same_state(a, b):
    """Bitwise equality of two (nested) checkpoint parts."""
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    return a == b


def without_seconds(rows):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


def test_runs_are_deterministic_and_resume_exactly(scene_root, micro, tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    train.main(args(scene_root, micro, a))
    train.main(args(scene_root, micro, b))
    # Stopped after 2 steps, then the same command again: the run picks up where it was.
    train.main(args(scene_root, micro, c, "--stop-after", "2"))
    assert checkpoint(c)["step"] == 2
    train.main(args(scene_root, micro, c))
    ka, kb, kc = checkpoint(a), checkpoint(b), checkpoint(c)
    assert ka["step"] == kc["step"] == 4 and ka["samples"] == kc["samples"] == 8
    for part in ("model", "optimizer", "scheduler"):
        assert same_state(ka[part], kb[part]), part
        assert same_state(ka[part], kc[part]), part
    assert same_state(ka["rng"]["torch"], kc["rng"]["torch"])
    assert without_seconds(ka["history"]) == without_seconds(kc["history"])
    # The run actually trained: parameters moved and the learning rate followed the schedule.
    init = train.build_model(MICRO, 3, "none").state_dict()
    assert not torch.equal(init["trunk.frame.attn.qkv.weight"], ka["model"]["trunk.frame.attn.qkv.weight"])
    lrs = [r["lr"] for r in ka["history"]]
    sched = train.lr_lambda(1, 4)
    assert lrs == pytest.approx([1e-3 * sched(s) for s in range(4)])
    # Progress records: every term per step, the curve as a PNG.
    rows = [json.loads(line) for line in open(a / "history.jsonl")]
    assert len(rows) == 4 and all(set(train.TERMS) <= set(r) for r in rows)
    assert open(a / "loss.png", "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    # A resumed run refuses a changed recipe rather than silently becoming another run.
    with pytest.raises(SystemExit, match="--lr"):
        train.main(args(scene_root, micro, c, "--lr", "2e-3", "--steps", "4"))


def test_two_gloo_processes_make_the_update_of_one(scene_root, micro, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    train.main(args(scene_root, micro, one, "--steps", "2"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           os.path.join(HERE, "train.py"), *args(scene_root, micro, two, "--steps", "2")]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    k1, k2 = checkpoint(one), checkpoint(two)
    assert k2["samples"] == k1["samples"] == 4
    worst = max((k1["model"][n] - k2["model"][n]).abs().max().item() for n in k1["model"]
                if k1["model"][n].is_floating_point())
    # Same samples, same mean: only the order of the gradient sums differs (float32).
    assert worst < 1e-6, worst
    for r1, r2 in zip(k1["history"], k2["history"]):
        for t in train.TERMS:
            assert r1[t] == pytest.approx(r2[t], rel=1e-5, abs=1e-6)


def test_export_writes_model_md_files(scene_root, micro, tmp_path):
    run = tmp_path / "run"
    train.main(args(scene_root, micro, run, "--steps", "2"))
    state = checkpoint(run)["model"]
    names = s2s.expected_weight_names(MICRO)
    for dtype, torch_dtype in (("f32", torch.float32), ("f16", torch.float16)):
        path = str(tmp_path / f"w_{dtype}.safetensors")
        train.main(["--out", str(run), "--export", path, "--export-dtype", dtype])
        with safe_open(path, "pt") as f:
            meta = f.metadata()
            assert set(f.keys()) == set(names)
            for k in names:
                t = f.get_tensor(k)
                assert tuple(t.shape) == tuple(names[k]) and t.dtype == torch_dtype, k
                assert torch.equal(t, state[k].to(torch_dtype)), k
        assert meta["format"] == "s2s-mvs" and meta["format_version"] == "1"
        assert json.loads(meta["config"]) == MICRO
        training = json.loads(meta["training"])
        assert training["size"] == "56x84" and training["views"] == 3 and training["steps"] == 2
        assert training["seed"] == 3 and set(training["losses"]) == set(train.TERMS)
    binary = os.path.join(ROOT, "target", "release", "s2smvs")
    if not os.path.exists(binary):
        pytest.skip(f"{binary} absent (cargo build --release -p s2smvs): the engine's load is not checked")
    # The engine loads the file unchanged and, without --size, runs at its training size.
    scene = os.path.join(scene_root, "scene_000")
    out = tmp_path / "recon"
    big = tmp_path / "big"
    from conftest import write_scene
    write_scene(str(big), views=3, h=112, w=168)
    run = subprocess.run([binary, "reconstruct", "--colmap", str(big / "sparse"), "--images", str(big / "images"),
                          "--weights", str(tmp_path / "w_f16.safetensors"), "--out", str(out), "--no-colmap"],
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr
    report = json.load(open(out / "report.json"))
    assert report["processing_size"] == {"height": 56, "width": 84}, report["processing_size"]
    assert os.path.isdir(scene)


def test_encoder_and_matcher_initialise_from_published_layouts(tmp_path):
    torch.manual_seed(5)
    source = s2s.S2SMVS(s2s.TINY_CONFIG)
    enc = source.encoder.state_dict()
    # Depth-Anything-V2: `pretrained.` names beside its depth head.
    da2 = {f"pretrained.{k}": v for k, v in enc.items()}
    da2["depth_head.scratch.output_conv1.weight"] = torch.zeros(2)
    torch.save(da2, tmp_path / "da2.pth")
    # DINOv2 hub state dict: bare names, as safetensors here.
    save_file({k: v.contiguous() for k, v in enc.items()}, str(tmp_path / "dinov2.safetensors"))
    resnet = torchvision.models.resnet18(weights=None)
    torch.save(resnet.state_dict(), tmp_path / "resnet18.pth")
    for path in ("da2.pth", "dinov2.safetensors"):
        model = train.build_model(s2s.TINY_CONFIG, 0, "none")
        train.init_from(model, str(tmp_path / path), "encoder")
        for k, v in model.encoder.state_dict().items():
            assert torch.equal(v, enc[k]), (path, k)
    model = train.build_model(s2s.TINY_CONFIG, 0, "none")
    train.init_from(model, str(tmp_path / "resnet18.pth"), "matcher")
    rs = resnet.state_dict()
    for k, v in model.matcher.state_dict().items():
        assert torch.equal(v, rs[k]), k
    # A ViT of another size, or one with registers, is refused by tensor name.
    torch.save({**da2, "pretrained.pos_embed": torch.zeros(1, 1 + 37 * 37, 64)}, tmp_path / "big.pth")
    with pytest.raises(SystemExit, match="pos_embed.*shape"):
        train.init_from(train.build_model(s2s.TINY_CONFIG, 0, "none"), str(tmp_path / "big.pth"), "encoder")
    torch.save({**da2, "pretrained.register_tokens": torch.zeros(1, 4, 64)}, tmp_path / "reg.pth")
    with pytest.raises(SystemExit, match="register_tokens"):
        train.init_from(train.build_model(s2s.TINY_CONFIG, 0, "none"), str(tmp_path / "reg.pth"), "encoder")


def test_ablations_leave_their_prior_out(scene_root):
    from data import MultiViewDataset
    s = MultiViewDataset([scene_root], 3, (56, 84))[0]
    model = train.build_model(s2s.TINY_CONFIG, 0, "none")
    full = s2s.run(model, s.images, s.K, s.R, s.t, sampler="grid_sample")
    no_ray = s2s.run(model, s.images, s.K, s.R, s.t, ablation="no_ray_map", sampler="grid_sample")
    no_cost = s2s.run(model, s.images, s.K, s.R, s.t, ablation="no_cost_volume", sampler="grid_sample")
    assert "global_volume" in full and "global_volume" not in no_cost
    assert not torch.equal(full["depth"], no_ray["depth"]) and not torch.equal(full["depth"], no_cost["depth"])
    # What an ablation leaves out gets no gradient (and DDP no unused parameters).
    for name, frozen in (("no_ray_map", "ray_embed."), ("no_cost_volume", "cost_merge.")):
        m = train.build_model(s2s.TINY_CONFIG, 0, name)
        assert all(not p.requires_grad for n, p in m.named_parameters() if n.startswith(frozen))
