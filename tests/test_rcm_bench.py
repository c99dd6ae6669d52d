"""bench_rcm returns the architecture's keys with measured (positive, finite) figures."""

import math

from lapclip.diagrams.experiments.bench_rcm import bench_rcm


def test_bench_rcm_keys_and_values():
    out = bench_rcm(repeats=1, steps=300)
    for key in ("qp_solve_ms_p50", "controller_step_ms_p50", "plan_ms_p50"):
        assert out[key] is not None and math.isfinite(out[key]) and out[key] > 0.0, key
    assert out["qp_solve_ms_p50"] < out["controller_step_ms_p50"]   # the step includes the QP
    assert out["plans_ok"] >= 6
