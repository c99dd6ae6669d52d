"""`lapclip replay`: re-running (fake) perception on a logged run agrees with the log; disagreement fails."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from lapclip.diagrams.cli.replay import add_replay_arguments, run_replay
from lapclip.diagrams.experiments.replay import load_captures, replay_captures
from lapclip.systems.logger.fixtures import fake_labels, fake_localize, fake_segment, make_cloud
from lapclip.systems.logger.mcap_log import McapLog


def _write_run(path, n_captures=3, close=True, labelled=True):
    """A log as the diagram writes it, with perception by the fake segmenter and localizer."""
    mlog = McapLog(path, chunk_size=16384)
    for i in range(n_captures):
        cloud = make_cloud(i, n=400, labelled=labelled)
        seg = fake_segment(cloud.points, i)
        mlog.log_cloud(0.5 * i, cloud)
        mlog.log_segmentation(0.5 * i + 0.1, seg)
        mlog.log_localization(0.5 * i + 0.2, fake_localize(seg))
    if close:
        mlog.close()
    else:
        mlog.flush()
    return mlog


def _args(log, **kw):
    parser = argparse.ArgumentParser()
    add_replay_arguments(parser)
    argv = [str(log)]
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return parser.parse_args(argv)


def test_same_segmenter_agrees_and_exits_zero(tmp_path, capsys):
    _write_run(tmp_path / "log.mcap")
    out_json = tmp_path / "replay.json"
    rc = run_replay(_args(tmp_path, json=out_json), segment_fn=fake_labels, localize_fn=fake_localize)
    assert rc == 0
    table = capsys.readouterr().out
    assert "agree %" in table and "100.00" in table and "all within thresholds" in table
    data = json.loads(out_json.read_text())
    assert [c["capture_id"] for c in data["captures"]] == [0, 1, 2]
    assert all(c["agreement"] == 1.0 and c["gt_accuracy"] == 1.0 for c in data["captures"])
    assert all(max(c["target_shift_mm"].values()) < 1e-6 for c in data["captures"])
    assert len(data["captures"][0]["target_shift_mm"]) == 6


def test_a_different_segmenter_is_flagged(tmp_path, capsys):
    _write_run(tmp_path / "log.mcap")

    def shifted(points_C):  # moves the class boundaries by 1 cm: some labels and all targets change
        return fake_labels(np.asarray(points_C) + [0.01, 0.0, 0.0])

    captures, _ = load_captures(tmp_path / "log.mcap")
    results = replay_captures(captures, shifted, fake_localize)
    assert all(0.5 < r.agreement < 0.99 for r in results)
    assert all(r.max_shift_m > 1e-3 for r in results)
    assert run_replay(_args(tmp_path / "log.mcap"), segment_fn=shifted, localize_fn=fake_localize) == 3
    assert "beyond thresholds: captures [0, 1, 2]" in capsys.readouterr().out
    # With generous thresholds the same replay passes.
    assert run_replay(_args(tmp_path / "log.mcap", max_disagreement=60, max_target_shift_mm=100),
                      segment_fn=shifted, localize_fn=fake_localize) == 0


def test_segmenter_on_subsampled_points_is_compared_by_nearest_neighbour(tmp_path):
    _write_run(tmp_path / "log.mcap", n_captures=1)

    def every_other(points_C):
        seg = fake_segment(np.asarray(points_C)[::2])
        return seg

    captures, _ = load_captures(tmp_path / "log.mcap")
    (result,) = replay_captures(captures, every_other, None)
    assert 0.9 < result.agreement <= 1.0 and result.target_shift_m == {}


def test_interrupted_log_replays_its_complete_captures(tmp_path, capsys):
    mlog = _write_run(tmp_path / "log.mcap", n_captures=2, close=False, labelled=False)
    try:
        rc = run_replay(_args(tmp_path / "log.mcap", no_localize=True), segment_fn=fake_labels)
        assert rc == 0
        out = capsys.readouterr().out
        assert "log ends early" in out and "2 captures" in out
        captures, read = load_captures(tmp_path / "log.mcap")
        assert read.truncated and captures[0].gt_labels is None
    finally:
        mlog.close()


def test_user_mistakes_exit_one(tmp_path, capsys):
    assert run_replay(_args(tmp_path / "missing.mcap"), segment_fn=fake_labels) == 1
    assert "no such log" in capsys.readouterr().err
    (tmp_path / "junk.mcap").write_bytes(b"junk junk junk")
    assert run_replay(_args(tmp_path / "junk.mcap"), segment_fn=fake_labels) == 1
    assert "not an MCAP file" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    with McapLog(empty / "log.mcap") as mlog:
        mlog.log_status(0.0, "gate", "hold")
    assert run_replay(_args(empty), segment_fn=fake_labels) == 1
    assert "holds no clouds" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _args(tmp_path, max_disagreement="lots")


def test_replay_with_the_real_localizer_and_the_logged_scenario_config(tmp_path, capsys):
    bench = pytest.importorskip("lapclip.diagrams.experiments.bench_localizer")
    from scipy.spatial import cKDTree

    from lapclip.diagrams.experiments.replay import default_localize_fn, localizer_config_from_scenario
    from lapclip.systems.localizer.config import LocalizerConfig
    from lapclip.systems.types import Cloud, Segmentation

    regions, X_WC = bench.realistic_regions(2, seed=3)
    rng = np.random.default_rng(0)
    background = (regions[0].mean(axis=0) + rng.normal(size=(300, 3)) * 0.03).astype(np.float32)
    points = np.concatenate([regions[0], regions[1], background]).astype(np.float32)
    truth = np.concatenate([np.full(len(regions[0]), 1), np.full(len(regions[1]), 2),
                            np.zeros(len(background))]).astype(np.uint8)
    tree = cKDTree(points)

    def lookup_segmenter(points_C):  # reproduces the ground truth: a perfect, deterministic segmenter
        return truth[tree.query(points_C)[1]]

    scenario = "random_seed: 0\nlocalizer:\n  min_points: 15\n  vessel_radius_m: 0.0025\n"
    config, note = localizer_config_from_scenario(scenario)
    assert note == "the logged scenario's localizer config" and config.vessel_radius_m == 0.0025
    assert localizer_config_from_scenario(None)[0] == LocalizerConfig()
    localize = default_localize_fn(config)
    with McapLog(tmp_path / "log.mcap") as mlog:
        mlog.log_scenario(0.0, scenario)
        cloud = Cloud(points=points, X_WC=X_WC, time=0.0, labels=truth, capture_id=0, reason="")
        seg = Segmentation(points=points, labels=lookup_segmenter(points), scores=np.zeros((len(points), 3)),
                           X_WC=X_WC, model_id="lookup", capture_id=0, reason="")
        loc = localize(seg)
        assert sum(t.found for t in loc.targets) == 6
        mlog.log_cloud(0.0, cloud)
        mlog.log_segmentation(0.1, seg)
        mlog.log_localization(0.2, loc)
    assert run_replay(_args(tmp_path, json=tmp_path / "r.json"), segment_fn=lookup_segmenter) == 0
    out = capsys.readouterr().out
    assert "localizing with the logged scenario's localizer config" in out
    (capture,) = json.loads((tmp_path / "r.json").read_text())["captures"]
    assert capture["agreement"] == 1.0 and len(capture["target_shift_mm"]) == 6
    assert max(capture["target_shift_mm"].values()) < 1e-6
