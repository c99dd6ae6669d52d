"""bench_rcm returns the architecture's keys with measured (positive, finite) figures; plan_sweep plans the
reachability sweep's targets and refuses the unreachable ones."""

import math

import pytest

from lapclip.diagrams.experiments.bench_rcm import bench_rcm, plan_sweep


def test_bench_rcm_keys_and_values():
    out = bench_rcm(repeats=1, steps=300)
    for key in ("qp_solve_ms_p50", "controller_step_ms_p50", "plan_ms_p50"):
        assert out[key] is not None and math.isfinite(out[key]) and out[key] > 0.0, key
    assert out["qp_solve_ms_p50"] < out["controller_step_python_ms_p50"]   # the Python step includes the QP
    if out["controller_native"]:                  # the C++ step (QP included) beats the Python path's QP alone
        assert out["controller_step_ms_p50"] < out["qp_solve_ms_p50"]
    assert out["plans_ok"] >= 6


@pytest.mark.slow
def test_plan_sweep_plans_every_target_and_refuses_the_unreachable():
    out = plan_sweep()
    assert out["targets"] == 72 and out["planned"] == 72, out["failures"]
    assert 0.5 <= out["exact_spin_fraction"] <= 1.0
    assert out["max_spin_offset_deg"] <= 10.0 + 1e-6
    assert all(not r["ok"] and r["reason"].startswith("unreachable") for r in out["refusals"])
    assert 0.0 < out["plan_ms_p50"] <= out["plan_ms_p90"] <= out["plan_ms_max"]
