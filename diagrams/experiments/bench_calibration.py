"""The tool registration's speed (``lapclip bench``): ``registration_ms_p50`` and ``_p90``, one capture of the Sim bench
(the shaft found in the raw cloud and fitted, systems/calibration/registration.py), with the arm at home."""

from __future__ import annotations

import numpy as np


def bench_registration(scenario, raw_C: np.ndarray, X_WC, repeats: int = 10) -> dict:
    """ms per capture (p50 and p90 of ``repeats``) of observe_tool on the raw cloud ``raw_C`` (N, 3) in C, m, with
    the believed pose X_WC; also ``registration_points`` (the shaft's inliers) and ``registration_ok``."""
    from lapclip.diagrams.scenario import X_WR
    from lapclip.models.robot import MakePandaPlant
    from lapclip.systems.calibration.registration import observe_tool

    plant, _, _ = MakePandaPlant()
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, np.asarray(scenario.robot.q_home, float))
    X_WS = plant.GetFrameByName("clip_shaft").CalcPoseInWorld(context)
    p_WR = X_WR(scenario).translation()
    obs = [observe_tool(raw_C, X_WS, X_WC, scenario.calibration, p_WR=p_WR) for _ in range(repeats)]
    ms = 1e3 * np.array([o.elapsed_s for o in obs])
    return {"registration_ms_p50": float(np.percentile(ms, 50)), "registration_ms_p90": float(np.percentile(ms, 90)),
            "registration_points": int(obs[-1].fit.n_points), "registration_ok": bool(obs[-1].ok)}
