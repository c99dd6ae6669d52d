"""`lapclip bench` writes every key of docs/architecture.md (a smoke run of the cheap stages)."""

import json

import pytest

from lapclip.diagrams.cli import main
from lapclip.diagrams.experiments.bench import KEYS


def test_bench_writes_all_keys(tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "--json", str(out), "--quick", "--skip", "segmenter,generate,procedure"]) == 0
    result = json.loads(out.read_text())
    assert set(KEYS) <= set(result)
    assert result["qp_solve_ms_p50"] > 0 and result["localizer_ms_p50"] > 0
    assert result["perception_ms_p50"] > 0 and result["segmenter_ms_p50"] is None  # skipped: null
    assert 0 < result["clearance_ms_p50"] < result["plan_ms_p50"] and result["clearance_points"] > 0
    assert result["registration_ok"] and result["registration_ms_p50"] > 0  # the shaft found at home
    assert result["machine"]["cores"] >= 1 and result["machine"]["drake"].startswith("1.")
    assert result["perception_ms_p90"] >= result["perception_ms_p50"] > result["perception_segment_ms_p50"] > 0
    for key in ("qp_solve_ms", "controller_step_ms", "clearance_ms", "registration_ms", "localizer_ms"):
        assert result[f"{key}_p90"] >= result[f"{key}_p50"] > 0  # every timed figure with its p50 and p90
    assert result["machine"]["load_start"]["runnable_others"] >= 0 and "load_end" in result["machine"]


def test_busy_neighbour_is_bounded_and_killed():
    from lapclip.diagrams.experiments.bench_segmenter import busy_process, percentiles

    with busy_process(seconds=30) as proc:
        assert proc.poll() is None  # spinning beside us
    assert proc.poll() is not None  # killed on exit
    p = percentiles("x_ms", [1.0, 2.0, 3.0, 4.0, 100.0])
    assert p == {"x_ms_p50": 3.0, "x_ms_p90": pytest.approx(61.6)}


def test_segmenter_figures_alone_and_beside_a_busy_process():
    from lapclip.diagrams.experiments.bench_segmenter import bench_segmenter

    r = bench_segmenter(threads=2, repeats=3, include_train=False, n_points=1200)
    for key in ("segmenter_ms", "segmenter_tta8_ms", "segmenter_tta8_shared_ms", "segmenter_tta8_batch_ms",
                "segmenter_loaded_ms",
                "segmenter_loaded_fixed_ms", "segmenter_reference_ms"):
        assert 0 < r[f"{key}_p50"] <= r[f"{key}_p90"], key
    assert r["segmenter_loaded_ratio"] == r["segmenter_loaded_ms_p50"] / r["segmenter_ms_p50"]
    assert 1 <= r["segmenter_loaded_threads"] <= r["segmenter_threads"] <= 2
    assert r["train_step_ms"] is None
