"""Training: overfit one batch, checkpoints (round trip, mismatch), resume, frozen layers, DDP smoke run."""

import dataclasses
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lapclip.systems.pointcloud.samples import make_sample, write_sample
from lapclip.systems.segmenter.checkpoint import (
    CheckpointError,
    average_checkpoints,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from lapclip.systems.segmenter.config import TrainConfig
from lapclip.systems.segmenter.networks import make_network
from lapclip.systems.segmenter.training import losses
from lapclip.systems.segmenter.training.trainer import CloudDataset, TrainError, split_indices, train


def toy_sample(seed: int, n: int = 400, kind: str = "phantom") -> dict:
    """A plane with two 'vessels' (label 5/6 with target parts 1/2), gallbladder blob (3) and fat (4)."""
    rng = np.random.default_rng(seed)
    m = n // 2
    plane = np.c_[rng.uniform(-0.1, 0.1, m), rng.uniform(-0.08, 0.08, m), np.full(m, 1.35)]
    k = (n - m) // 4
    t1 = rng.uniform(-0.06, 0.06, k)
    duct = np.c_[t1, np.full(k, -0.03), np.full(k, 1.33)]
    t2 = rng.uniform(-0.06, 0.06, k)
    art = np.c_[t2, np.full(k, 0.03), np.full(k, 1.33)]
    gb = np.c_[rng.normal(-0.08, 0.01, k), rng.normal(0, 0.01, k), rng.normal(1.32, 0.005, k)]
    r = n - m - 3 * k
    fat = np.c_[rng.normal(0.08, 0.01, r), rng.normal(0, 0.01, r), rng.normal(1.32, 0.005, r)]
    pts = np.vstack([plane, duct, art, gb, fat]) + rng.normal(0, 0.0005, (n, 3))
    lab = np.r_[np.zeros(m), np.where(np.abs(t1) < 0.03, 1, 5), np.where(np.abs(t2) < 0.03, 2, 6),
                np.full(k, 3), np.full(r, 4)].astype(np.uint8)
    return make_sample(pts, lab, np.eye(4), [640, 480, 500, 500, 320, 240], kind, seed,
                       target_centres_C={"cystic_duct": [0, -0.03, 1.33], "cystic_artery": [0, 0.03, 1.33]},
                       centrelines_C={"cystic_duct": np.c_[np.linspace(-.06, .06, 20), np.full(20, -.03),
                                                           np.full(20, 1.33)],
                                      "cystic_artery": np.c_[np.linspace(-.06, .06, 20), np.full(20, .03),
                                                             np.full(20, 1.33)]},
                       radii={"cystic_duct": 0.0025, "cystic_artery": 0.0025})


def make_dataset(folder: Path, count: int, n: int = 400, seed0: int = 0, kind: str = "phantom") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        write_sample(folder / f"sample_{i:06d}.npz", toy_sample(seed0 + i, n, kind))
    return folder


def test_overfit_one_batch():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    s = toy_sample(0, 300)
    x = torch.from_numpy(s["points"]).unsqueeze(0)
    y = torch.from_numpy(s["labels"].astype(np.int64)).unsqueeze(0)
    net = make_network("ptnet", 7).train()
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    first = None
    for _ in range(60):
        loss = losses.weighted_ce(net(x), y, None)
        first = first if first is not None else float(loss.detach())
        opt.zero_grad(); loss.backward(); opt.step()
    net.eval()
    with torch.inference_mode():
        acc = float((net(x).argmax(-1) == y).float().mean())
    assert float(loss.detach()) < 0.3 * first and acc > 0.9


def test_split_is_seeded_and_disjoint():
    a_tr, a_va = split_indices(50, 0.1, 3)
    b_tr, b_va = split_indices(50, 0.1, 3)
    assert np.array_equal(a_va, b_va) and len(a_va) == 5 and not set(a_tr) & set(a_va)
    assert not np.array_equal(split_indices(50, 0.1, 4)[1], a_va)


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    torch.manual_seed(0)
    net = make_network("ptnet", 7).eval()
    p = save_checkpoint(tmp_path / "m.pt", net, num_classes=7, class_weights=[0.1] * 7)
    assert p.stat().st_size < 8e6  # compact (fp16)
    loaded, ck = load_checkpoint(p, arch="ptnet", num_classes=7)
    x = torch.rand(1, 200, 3)
    with torch.inference_mode():
        assert torch.allclose(net(x), loaded(x), atol=5e-2)
    assert not loaded.training
    with pytest.raises(CheckpointError, match="'ptnet' network, 'reference'"):
        load_checkpoint(p, arch="reference")
    with pytest.raises(CheckpointError, match="7 classes, 3 expected"):
        load_checkpoint(p, num_classes=3)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(tmp_path / "bad.pt")
    ref = make_network("reference", 7)
    ref.mlp_input.bn.running_var.fill_(1e-9)  # below fp16's range: buffers must stay fp32
    loaded, _ = load_checkpoint(save_checkpoint(tmp_path / "r.pt", ref, num_classes=7))
    assert torch.equal(loaded.mlp_input.bn.running_var, ref.mlp_input.bn.running_var)


def test_average_checkpoints(tmp_path):
    torch.manual_seed(0)
    a, b = make_network("ptnet", 7), make_network("ptnet", 7)
    pa = save_checkpoint(tmp_path / "a.pt", a, num_classes=7)
    pb = save_checkpoint(tmp_path / "b.pt", b, num_classes=7, merge_mode="probability")
    out = average_checkpoints([pa, pb], tmp_path / "avg.pt")
    m, ck = load_checkpoint(out)
    k = "mlp_output.2.weight"
    want = (a.state_dict()[k].half().float() + b.state_dict()[k].half().float()) / 2
    assert torch.allclose(m.state_dict()[k], want, atol=2e-3)
    assert ck["merge_mode"] == "probability" and ck["train_info"]["averaged_from"] == ["a.pt", "b.pt"]
    assert ck["decode"] == "region"                       # the last input's decoding, unless one is given
    assert read_checkpoint(average_checkpoints([pa, pb], tmp_path / "m.pt", decode="middle"))["decode"] == "middle"
    pr = save_checkpoint(tmp_path / "r.pt", make_network("reference", 7), num_classes=7)
    with pytest.raises(CheckpointError, match="only checkpoints of one network"):
        average_checkpoints([pa, pr], tmp_path / "bad.pt")


def test_pretrain_resume_then_finetune_keeps_frozen_layers(tmp_path, capsys):
    data = make_dataset(tmp_path / "data", 6)
    cfg = TrainConfig(stage="pretrain", epochs=1, batch=2, points=256, hold_out=0.34, max_steps_per_epoch=2)
    train(cfg, data, tmp_path / "pre", progress=False)
    assert "epoch 1/1: lr 0.0005, train_loss " in capsys.readouterr().err  # a line per epoch, even without a bar
    for f in ("model.pt", "last.pt", "log.json", "log.csv", "loss.png"):
        assert (tmp_path / "pre" / f).is_file()
    cfg.epochs = 2
    train(cfg, data, tmp_path / "pre", resume=True, progress=False)
    rows = json.loads((tmp_path / "pre" / "log.json").read_text())
    assert [r["epoch"] for r in rows] == [0, 1]
    assert rows[1]["lr"] == pytest.approx(5e-4 * 0.98)
    pre, _ = load_checkpoint(tmp_path / "pre" / "model.pt")
    ft_cfg = TrainConfig(stage="finetune", epochs=1, batch=2, points=256, hold_out=0.34, max_steps_per_epoch=2)
    train(ft_cfg, data, tmp_path / "ft", init=tmp_path / "pre" / "model.pt", progress=False)
    ft, ck = load_checkpoint(tmp_path / "ft" / "model.pt")
    assert ck["merge_mode"] == "logit" and ck["train_info"]["stage"] == "finetune"
    # Each stage records how its network is decoded by default (a TrainConfig.decode overrides it).
    assert read_checkpoint(tmp_path / "pre" / "model.pt")["decode"] == "region" and ck["decode"] == "completed"
    # ... and how many test-time views the Segmenter averages (fine-tuned networks: 8, chosen on validation).
    assert read_checkpoint(tmp_path / "pre" / "model.pt")["tta"] == 1 and ck["tta"] == 8
    with pytest.raises(TrainError, match="tta"):  # refused before anything is written
        train(dataclasses.replace(ft_cfg, tta=-1), data, tmp_path / "bad", init=tmp_path / "pre" / "model.pt",
              progress=False)
    assert not (tmp_path / "bad").exists()
    assert len(ck["class_weights"]) == 3  # weights of the 3 fine-tuning labels
    sp, sf = pre.state_dict(), ft.state_dict()
    for name in sp:
        if not name.startswith(("mlp_output", "transition_up", "transformers_up")):
            assert torch.equal(sp[name], sf[name]), f"frozen parameter {name} changed"
    assert any(not torch.equal(sp[n], sf[n]) for n in sp if n.startswith("mlp_output"))


def test_training_class_weights_from_train_split_only(tmp_path):
    data = make_dataset(tmp_path / "d", 4)
    paths = sorted(data.glob("*.npz"))
    ds = CloudDataset(paths[:2], 3, 128)
    from lapclip.systems.segmenter.training.trainer import training_class_counts

    c = training_class_counts(ds, 3)
    ref = sum(np.bincount(np.load(p)["labels"].clip(0, 2) * (np.load(p)["labels"] < 3), minlength=3)
              for p in paths[:2])
    assert np.array_equal(c, ref)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_cpu_processes(tmp_path):
    data = make_dataset(tmp_path / "data", 8, n=200)
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(_free_port()), "-m", "lapclip.diagrams.cli", "train", "pretrain", "--data", str(data),
           "--out", str(out), "--epochs", "1", "--batch", "2", "--points", "128", "--max-steps", "2",
           "--no-progress", "--device", "cpu"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    ranks = [json.loads((out / f"ddp_rank{i}.json").read_text()) for i in (0, 1)]
    assert ranks[0]["checksum"] == pytest.approx(ranks[1]["checksum"], rel=1e-9)  # gradients all-reduced
    _, ck = load_checkpoint(out / "model.pt")
    assert ck["train_info"]["world_size"] == 2
