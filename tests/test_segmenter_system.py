"""Segmenter, OracleSegmenter, SegmenterSystem ports, evaluation and the CLI hooks."""

import argparse
import json

import numpy as np
import pytest
import torch
from pydrake.math import RigidTransform
from test_segmenter_train import make_dataset, toy_sample

from lapclip.diagrams.experiments.evaluate import evaluate_dataset
from lapclip.systems.segmenter.checkpoint import CheckpointError, save_checkpoint
from lapclip.systems.segmenter.config import SegmenterConfig
from lapclip.systems.segmenter.metrics import cloud_iou, cloud_miou, dataset_miou
from lapclip.systems.segmenter.networks import make_network
from lapclip.systems.segmenter.segmenter import OracleSegmenter, Segmenter, SegmenterSystem
from lapclip.systems.types import Cloud, Segmentation

# The shipped weights measured 0.81 target mIoU on the first 4 clouds of the held-out seed-31 phantom set
# (0.83 on all 72, with region decoding; an untrained network scores ~0.03). The floor sits below the
# 0.80 goal by the spread of 4-cloud means, so it catches a broken checkpoint, loader or decoder.
SHIPPED_TARGET_MIOU_FLOOR = 0.70


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("w") / "tiny.pt"
    save_checkpoint(p, make_network("ptnet", 7), num_classes=7, merge_mode="logit")
    return p


def test_segment_and_bad_input(weights):
    seg = Segmenter(SegmenterConfig(threads=1), weights=weights)
    s = toy_sample(1, 300)
    r = seg.segment(s["points"])
    assert r.ok and r.labels.shape == (300,) and r.scores.shape == (300, 3)
    assert set(np.unique(r.labels)) <= {0, 1, 2}
    assert np.allclose(r.scores.sum(1), 1, atol=1e-5)
    assert np.array_equal(r.labels, seg.segment(s["points"]).labels)  # deterministic
    bad = {"few": s["points"][:10], "nan": np.where(np.arange(300)[:, None] == 5, np.nan, s["points"]),
           "shape": s["points"][:, :2], "dtype": s["points"].astype(np.int32), "list": s["points"].tolist()}
    for name, pts in bad.items():
        out = seg.segment(pts)
        assert not out.ok and out.reason.startswith("not segmented: "), name
    assert "NaN" in seg.segment(bad["nan"]).reason and "< 64" in seg.segment(bad["few"]).reason


def test_region_decoding_is_the_default_and_argmax_matches_the_scores(weights):
    s = toy_sample(1, 300)
    region = Segmenter(SegmenterConfig(threads=1), weights=weights)
    argmax = Segmenter(SegmenterConfig(threads=1, decode="argmax"), weights=weights)
    assert region.model_id.endswith("+region") and not argmax.model_id.endswith("+region")
    a, r = argmax.segment(s["points"]), region.segment(s["points"])
    assert np.array_equal(a.labels, a.scores.argmax(1)) and np.array_equal(a.scores, r.scores)
    assert set(np.unique(r.labels)) <= {0, 1, 2}
    with pytest.raises(ValueError, match="decode must be"):
        Segmenter(SegmenterConfig(decode="crf"), weights=weights)


def test_decoding_defaults_to_what_the_checkpoint_records(tmp_path):
    """A fine-tuned checkpoint records "middle" (train.DEFAULT_DECODE): the Segmenter follows it unless the
    config names a decoding, and an older file without the field decodes by region."""
    torch.manual_seed(0)
    net = make_network("ptnet", 7)
    middle = save_checkpoint(tmp_path / "ft.pt", net, num_classes=7, merge_mode="probability", decode="middle")
    assert Segmenter(SegmenterConfig(threads=1), weights=middle).decode == "middle"
    assert Segmenter(SegmenterConfig(threads=1, decode="region"), weights=middle).model_id.endswith("+region")
    old = tmp_path / "old.pt"
    ck = torch.load(middle, weights_only=True)
    del ck["decode"]
    torch.save(ck, old)
    assert Segmenter(SegmenterConfig(threads=1), weights=old).decode == "region"
    ck["decode"] = "crf"
    torch.save(ck, old)
    with pytest.raises(CheckpointError, match="unknown decode 'crf'"):
        Segmenter(SegmenterConfig(threads=1), weights=old)
    # "debiased" (an earlier fine-tuning default) needs the training's class weights and divides them out
    with pytest.raises(CheckpointError, match="needs the training's class weights"):
        Segmenter(SegmenterConfig(threads=1, decode="debiased"), weights=middle)
    ft = save_checkpoint(tmp_path / "ft3.pt", net, num_classes=7, merge_mode="probability", decode="debiased",
                         class_weights=[0.01, 0.5, 0.5])
    seg = Segmenter(SegmenterConfig(threads=1), weights=ft)
    s = toy_sample(2, 300)
    r = seg.segment(s["points"])
    argmax = Segmenter(SegmenterConfig(threads=1, decode="argmax"), weights=ft).segment(s["points"])
    assert seg.decode == "debiased" and r.ok and np.array_equal(r.scores, argmax.scores)
    bias = np.array([0.01, 0.5, 0.5]) ** 0.5
    assert np.array_equal(r.labels, (r.scores / bias).argmax(1))
    # "completed" (the fine-tuning default): those regions grown to 60 mm
    from lapclip.systems.segmenter.decode import completed_labels

    done = save_checkpoint(tmp_path / "ft4.pt", net, num_classes=7, merge_mode="probability", decode="completed",
                           class_weights=[0.01, 0.5, 0.5])
    seg = Segmenter(SegmenterConfig(threads=1), weights=done)
    c = seg.segment(s["points"])
    assert seg.decode == "completed" and c.ok and np.array_equal(c.scores, r.scores)
    assert np.array_equal(c.labels, completed_labels(s["points"], r.scores, [0.01, 0.5, 0.5]))
    with pytest.raises(CheckpointError, match="'completed' needs the training's class weights"):
        Segmenter(SegmenterConfig(threads=1, decode="completed"), weights=middle)


def test_test_time_views_average_the_network_over_fixed_rotations(tmp_path):
    """tta > 1 averages the network's probabilities over the cloud and tta - 1 rotations of it, which share the
    cloud's neighbourhoods (tta_shared; False: each view its own); a checkpoint records its views (ptnet_wide.pt:
    8) and the config overrides them."""
    from lapclip.systems.segmenter.merging import merged_scores
    from lapclip.systems.segmenter.tta import test_time_copies

    torch.manual_seed(0)
    net = make_network("ptnet", 7)
    path = save_checkpoint(tmp_path / "tta.pt", net, num_classes=7, merge_mode="probability", decode="argmax",
                           tta=3)
    s = toy_sample(3, 300)
    seg = Segmenter(SegmenterConfig(threads=1), weights=path)
    assert seg.tta == 3 and seg.model_id.endswith("+tta3")
    r = seg.segment(s["points"])
    views = torch.from_numpy(test_time_copies(np.asarray(s["points"], np.float32), 3, 20.0))
    with torch.inference_mode():
        want = merged_scores(seg.model(views), "probability")[0].mean(0).numpy()  # each view its own structure
        shared = merged_scores(seg.model.forward_views(views, shared=True), "probability")[0].mean(0).numpy()
        one = merged_scores(seg.model(views[:1]), "probability")[0][0].numpy()
    assert r.ok and np.allclose(r.scores, want, atol=1e-5) and np.array_equal(r.labels, want.argmax(1))
    assert not np.allclose(want, one, atol=1e-4)  # the views do change the answer
    fast = Segmenter(SegmenterConfig(threads=1, tta_shared=True), weights=path).segment(s["points"])
    assert np.allclose(fast.scores, shared, atol=1e-5) and not np.allclose(fast.scores, want, atol=1e-4)
    single = Segmenter(SegmenterConfig(threads=1, tta=1), weights=path)
    assert single.tta == 1 and np.allclose(single.segment(s["points"]).scores, one, atol=1e-5)
    old = tmp_path / "old.pt"
    ck = torch.load(path, weights_only=True)
    del ck["tta"]
    torch.save(ck, old)
    assert Segmenter(SegmenterConfig(threads=1), weights=old).tta == 1  # files before the field: one pass
    with pytest.raises(ValueError, match="tta must be >= 0"):
        Segmenter(SegmenterConfig(threads=1, tta=-2), weights=path)
    with pytest.raises(ValueError, match="tta .* must be >= 1"):
        save_checkpoint(tmp_path / "bad.pt", net, num_classes=7, tta=0)


def test_checkpoint_errors_are_clear(weights, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        Segmenter(weights=tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="'reference' was asked"):
        Segmenter(SegmenterConfig(arch="reference"), weights=weights)


def test_oracle_segmenter():
    s = toy_sample(2, 200)
    r = OracleSegmenter().segment(s["points"], labels=s["labels"])
    assert r.ok and set(np.unique(r.labels)) == {0, 1, 2}
    assert not OracleSegmenter().segment(s["points"]).ok


def test_system_ports_and_update(weights):
    sys_ = SegmenterSystem(SegmenterConfig(threads=1, weights=str(weights)))
    ctx = sys_.CreateDefaultContext()
    s = toy_sample(3, 300)
    X = RigidTransform([0.1, 0.2, 0.3])
    sys_.GetInputPort("cloud").FixValue(ctx, Cloud(points=s["points"], X_WC=X, capture_id=4, reason=""))
    assert sys_.GetOutputPort("segmentation").Eval(ctx).capture_id == -1  # nothing until the update
    sys_.ExecuteForcedEvents(ctx)
    seg = sys_.GetOutputPort("segmentation").Eval(ctx)
    assert isinstance(seg, Segmentation) and seg.ok and seg.capture_id == 4 and len(seg.labels) == 300
    assert np.allclose(seg.X_WC.translation(), [0.1, 0.2, 0.3])
    assert "capture 4" in sys_.GetOutputPort("status").Eval(ctx)
    # a bad cloud gives a status with the reason, not an exception
    sys_.GetInputPort("cloud").FixValue(ctx, Cloud(points=s["points"][:5], capture_id=5, reason=""))
    sys_.ExecuteForcedEvents(ctx)
    assert "not segmented" in sys_.GetOutputPort("status").Eval(ctx)


def test_oracle_system_via_config():
    sys_ = SegmenterSystem(SegmenterConfig(use_ground_truth=True))
    ctx = sys_.CreateDefaultContext()
    s = toy_sample(4, 200)
    sys_.GetInputPort("cloud").FixValue(ctx, Cloud(points=s["points"], labels=s["labels"], capture_id=0, reason=""))
    sys_.ExecuteForcedEvents(ctx)
    seg = sys_.GetOutputPort("segmentation").Eval(ctx)
    assert seg.model_id.startswith("oracle") and (seg.labels == 1).sum() == (s["labels"] == 1).sum()


def test_iou_rules():
    iou = cloud_iou([0, 0, 1, 1], [0, 1, 1, 1], 3)
    assert np.allclose(iou[:2], [0.5, 2 / 3]) and np.isnan(iou[2])  # class 2 absent: ignored
    m, t = cloud_miou([0, 0, 1, 1], [0, 1, 1, 1])
    assert m == pytest.approx((0.5 + 2 / 3) / 2) and t == pytest.approx(2 / 3)
    d = dataset_miou([[0, 0, 1, 1]], [[0, 1, 1, 1]])
    assert d["pooled_target_miou"] == pytest.approx((2 / 3 + 0) / 2)  # reference rule scores it 0


def test_evaluate_oracle_and_cli(tmp_path, weights):
    data = make_dataset(tmp_path / "d", 2, n=300)
    res = evaluate_dataset(data, segmenter=OracleSegmenter(), spline_metrics=False, figure=tmp_path / "f.png")
    assert res["n_clouds"] == 2 and res["miou"] == 1.0 and res["target_miou"] == 1.0
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from lapclip.diagrams.cli.evaluate import add_evaluate_arguments, run_evaluate

    p = argparse.ArgumentParser()
    add_evaluate_arguments(p)
    out = tmp_path / "e.json"
    assert run_evaluate(p.parse_args(["--data", str(data), "--weights", str(weights), "--json", str(out),
                                      "--no-splines", "--threads", "1"])) == 0
    js = json.loads(out.read_text())
    for k in ("n_clouds", "miou", "target_miou", "spline_found_rate", "chamfer_mm", "success_rate", "per_target"):
        assert k in js
    assert run_evaluate(p.parse_args(["--data", str(tmp_path / "nope"), "--json", str(out)])) == 1
    assert run_evaluate(p.parse_args(["--data", str(data), "--weights", str(tmp_path / "x.pt"),
                                      "--json", str(out)])) == 1


def test_configs_load_from_yaml():
    from pydrake.common.yaml import yaml_load_typed

    from lapclip.systems.segmenter.config import AugmentConfig, TrainConfig

    c = yaml_load_typed(schema=SegmenterConfig, data="{weights: x.pt, threads: 1, merge_mode: probability}")
    assert c.weights == "x.pt" and c.threads == 1 and c.merge_mode == "probability" and not c.use_ground_truth
    t = yaml_load_typed(schema=TrainConfig, data="{stage: finetune, epochs: 3, augment: {shear: 0.1}}")
    assert t.epochs == 3 and isinstance(t.augment, AugmentConfig) and t.augment.shear == 0.1
    assert yaml_load_typed(schema=TrainConfig, data="{}").augment is None


@pytest.mark.slow
def test_shipped_weights_on_fresh_held_out_phantom_clouds(tmp_path):
    """The shipped checkpoint on phantom clouds of the held-out test seed (31), generated here."""
    from lapclip.diagrams.experiments.generate import generate
    from lapclip.systems.segmenter.segmenter import resolve_weights

    path = resolve_weights(SegmenterConfig().weights)
    if not path.is_file():
        pytest.skip("no shipped weights")
    generate("phantom", 4, 31, tmp_path / "ph", workers=1, progress=False)
    res = evaluate_dataset(tmp_path / "ph", segmenter=Segmenter(SegmenterConfig(threads=1)), spline_metrics=False)
    assert res["n_clouds"] == 4
    assert res["target_miou"] > SHIPPED_TARGET_MIOU_FLOOR


def test_wide_weights_find_the_vessels_of_a_family_they_never_saw(tmp_path):
    """ptnet_wide.pt (its card) records middle decoding and 8 test-time views and, zero-shot on 4 fresh rodlet
    clouds of the test seed, scores any-identity target mIoU 0.85 (one view: 0.65; ptnet_phantom.pt: 0.50 on
    these 4)."""
    from lapclip.diagrams.experiments.generate import generate
    from lapclip.systems.segmenter.segmenter import resolve_weights

    path = resolve_weights("ptnet_wide.pt")
    seg = Segmenter(SegmenterConfig(threads=1), weights=path)
    assert seg.decode == "middle" and seg.tta == 8
    generate("phantom", 4, 31, tmp_path / "rod", workers=1, progress=False, family="rodlet")
    res = evaluate_dataset(tmp_path / "rod", segmenter=seg, spline_metrics=False)
    assert res["n_clouds"] == 4 and res["target_miou_any_identity"] > 0.70


def test_inference_threads_follow_the_free_cpus(tmp_path, monkeypatch):
    """One thread per CPU nobody else is running on, up to the config's threads (threads.py)."""
    from lapclip.systems.segmenter import threads

    fake = tmp_path / "loadavg"
    tasks = tmp_path / "task"
    for tid, state in ((11, "R"), (12, "S"), (13, "R")):  # this process: 2 threads runnable, one asleep
        (tasks / str(tid)).mkdir(parents=True)
        (tasks / str(tid) / "stat").write_text(f"{tid} (py thon) {state} 1 2 3\n")
    assert threads.runnable_own(str(tasks)) == 2 and threads.runnable_own() >= 1
    monkeypatch.setattr(threads, "usable_cpus", lambda: 4)
    for running, free in (("2", 4), ("3", 3), ("5", 1), ("9", 1)):
        fake.write_text(f"0.50 0.40 0.30 {running}/200 12345\n")
        assert threads.runnable_others(str(fake), str(tasks)) == int(running) - 2
        assert threads.free_cpus(samples=2, interval_s=0.0, path=str(fake), tasks=str(tasks)) == free
    assert threads.runnable_others(str(tmp_path / "missing")) is None
    assert threads.free_cpus(path=str(tmp_path / "missing")) == 4  # unknown load: every CPU counts
    fake.write_text("garbage\n")
    assert threads.runnable_others(str(fake)) is None
    monkeypatch.setattr(threads, "free_cpus", lambda: 1)
    assert threads.inference_threads(2) == 1 and threads.inference_threads(2, adapt=False) == 2
    monkeypatch.setattr(threads, "free_cpus", lambda: 3)
    assert threads.inference_threads(2) == 2
    old = torch.get_num_threads()
    try:
        assert threads.set_inference_threads(1) == 1 and torch.get_num_threads() == 1
        assert threads.inference_threads(0) == 1  # 0: torch's setting, left alone
    finally:
        torch.set_num_threads(old)
