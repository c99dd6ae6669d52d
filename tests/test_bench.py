"""`lapclip bench` writes every key of docs/architecture.md (a smoke run of the cheap stages)."""

import json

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
