"""Speed figures of the RCM stage and the reachability check of typical clip targets.

``bench_rcm()`` measures, on the Sim bench layout (trocar frame from :func:`bench_trocar`):
- qp_solve_ms_p50 (and _p90): one RcmQp.solve of the Python path (matrix assembly + osqp update +
  warm-started solve) on the sequence of problems of a real plan execution;
- controller_step_ms_p50: one RcmTracker.step (its C++ tracking step where the kernels are built:
  rcm/native_step.py; ``controller_native`` says which), controller_step_python_ms_p50 the Python path's
  (plant Jacobians from the cached context + OSQP + logic);
- plan_ms_p50: one ClipPlanner.plan_clip (ptsd path, diff-IK, toppra per phase, verification);
- clearance_ms_p50, _p90 (:func:`bench_clearance`, on a capture of the bench): the shaft clearance check of one plan.
All are wall-clock medians; on a shared machine the ``*_cpu_ms_p50`` figures (this thread's CPU time)
show the cost without the other processes' share.
"""

from __future__ import annotations

import time

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix


def bench_trocar() -> RigidTransform:
    """The Sim bench trocar frame R: the default Scenario's trocar (``X_WR`` of diagrams/scenario.py, the one
    home of the trocar pose; models.robot.Q_HOME passes the shaft through it with the tip 5 cm inside)."""
    from lapclip.diagrams.scenario import X_WR

    return X_WR()


# Six typical clip points in W (3 on the duct at y > 0, 3 on the artery at y < 0), metres.
TYPICAL_POINTS_W = np.array([
    [0.56, 0.03, 0.05], [0.60, 0.03, 0.04], [0.64, 0.03, 0.03],
    [0.56, -0.03, 0.05], [0.60, -0.03, 0.04], [0.64, -0.03, 0.03],
])


def clip_pose_through_trocar(p_WT: np.ndarray, jaw_normal_W: np.ndarray, X_WR: RigidTransform) -> RigidTransform:
    """Clip pose X_WT at p_WT (3,) with T_z along the line from the trocar through p_WT and T_y (the jaw
    normal, i.e. the vessel direction) as close as possible to jaw_normal_W (3,)."""
    p = np.asarray(p_WT, float)
    z = p - X_WR.translation()
    z /= np.linalg.norm(z)
    y = np.asarray(jaw_normal_W, float) - z * (z @ jaw_normal_W)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return RigidTransform(RotationMatrix(np.column_stack((x, y, z))), p)


def typical_targets(X_WR: RigidTransform | None = None):
    """[(name, X_WT)] for the six typical points, each with the jaw normal along W x (vessel along x,
    the phantom's course) and along W y. X_WR defaults to bench_trocar()."""
    X_WR = bench_trocar() if X_WR is None else X_WR
    out = []
    for i, p in enumerate(TYPICAL_POINTS_W):
        for axis_name, axis in (("x", (1.0, 0.0, 0.0)), ("y", (0.0, 1.0, 0.0))):
            out.append((f"p{i} {np.round(p, 3).tolist()} normal {axis_name}",
                        clip_pose_through_trocar(p, np.array(axis), X_WR)))
    return out


def reachability_report(planner=None, q_start=None, X_WR: RigidTransform | None = None) -> list[dict]:
    """Plans each typical target from q_start (default Q_HOME); returns [{name, ok, reason, plan_ms,
    duration_s, spin_offset_deg (the jaws' angle from the requested spin; None when refused)}]."""
    X_WR = bench_trocar() if X_WR is None else X_WR
    from lapclip.models.robot import Q_HOME, MakePandaPlant
    from lapclip.systems.rcm.planner import ClipPlanner

    if planner is None:
        plant, _, _ = MakePandaPlant()
        planner = ClipPlanner(plant, X_WR)
    q_start = Q_HOME if q_start is None else q_start
    rows = []
    for name, X in typical_targets(X_WR):
        t0 = time.perf_counter()
        plan = planner.plan_clip(q_start, X)
        rows.append({"name": name, "ok": plan.ok, "reason": plan.reason,
                     "plan_ms": (time.perf_counter() - t0) * 1e3,
                     "duration_s": plan.duration_s,
                     "spin_offset_deg": float(np.degrees(spin_offset_rad(plan.X_WT_target.rotation().matrix(),
                                                                         X.rotation().matrix()))) if plan.ok else None})
    return rows


def bench_rcm(repeats: int = 3, steps: int = 3000) -> dict:
    """{qp_solve_ms_p50, controller_step_ms_p50, plan_ms_p50, ...} on the Sim bench (see module doc).

    Args:
        repeats: plans per reachable typical target.
        steps: controller steps timed (at 1 kHz: seconds of plan execution x 1000).
    """
    from lapclip.models.robot import Q_HOME, MakePandaPlant
    from lapclip.systems.rcm.controller import RcmTracker
    from lapclip.systems.rcm.planner import ClipPlanner

    X_WR = bench_trocar()
    plant, _, _ = MakePandaPlant()
    planner = ClipPlanner(plant, X_WR)
    plan_ms, plan_cpu_ms, plans = [], [], []
    for _, X in typical_targets():
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            plan = planner.plan_clip(Q_HOME, X)
            dt, dc = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
            if not plan.ok:
                break
            plan_ms.append(dt)
            plan_cpu_ms.append(dc)
        else:
            plans.append(plan)
    out = {"qp_solve_ms_p50": None, "controller_step_ms_p50": None, "plan_ms_p50": None,
           "plan_ms_p90": None, "plans_ok": len(plans), "plans_tried": len(typical_targets())}
    if plan_ms:
        out["plan_ms_p50"] = float(np.percentile(plan_ms, 50))
        out["plan_ms_p90"] = float(np.percentile(plan_ms, 90))
        out["plan_cpu_ms_p50"] = float(np.percentile(plan_cpu_ms, 50))
    if not plans:
        return out
    # Controller: step through the first plan with an ideal position follower, timing each step: the
    # default tracker (its C++ step where the kernels are built) and the Python path, whose QP inputs are
    # recorded and solved again alone.
    cplant, _, _ = MakePandaPlant()
    plan = plans[0]
    tracker = RcmTracker(cplant, X_WR.translation())
    n_steps = min(steps, int(plan.duration_s / tracker.config.period_s))
    m, step_ms, step_cpu_ms = _time_steps(tracker, plan, n_steps)
    out["controller_step_ms_p50"] = float(np.percentile(step_ms[10:], 50))
    out["controller_step_ms_p90"] = float(np.percentile(step_ms[10:], 90))
    out["controller_step_cpu_ms_p50"] = float(np.percentile(step_cpu_ms[10:], 50))
    out["controller_native"] = tracker._native is not None
    python = RcmTracker(cplant, X_WR.translation(), native=False)
    qp_inputs = []
    orig_solve = python.qp.solve

    def recording_solve(*args, **kwargs):
        qp_inputs.append((args, kwargs))
        return orig_solve(*args, **kwargs)

    python.qp.solve = recording_solve
    _, py_ms, _ = _time_steps(python, plan, n_steps)
    python.qp.solve = orig_solve
    out["controller_step_python_ms_p50"] = float(np.percentile(py_ms[10:], 50))
    qp_ms, osqp_iter = [], []
    for args, kwargs in qp_inputs:
        t0 = time.perf_counter()
        orig_solve(*args, **kwargs)
        qp_ms.append((time.perf_counter() - t0) * 1e3)
        osqp_iter.append(python.qp.last_iter)
    out["qp_solve_ms_p50"] = float(np.percentile(qp_ms[10:], 50))
    out["qp_solve_ms_p90"] = float(np.percentile(qp_ms[10:], 90))
    out["qp_osqp_iterations_p50"] = float(np.percentile(osqp_iter, 50))
    out["controller_final_mode"] = m.mode
    return out


def _time_steps(tracker, plan, n_steps: int):
    """(memory, wall ms, thread CPU ms) of each of n_steps tracker steps through plan from its start."""
    from lapclip.systems.rcm.controller import ControllerMemory

    m = ControllerMemory()
    x = np.concatenate((plan.q[0], np.zeros(7)))
    period = tracker.config.period_s
    step_ms, step_cpu_ms = [], []
    for k in range(n_steps):
        t0, c0 = time.perf_counter(), time.thread_time()
        tracker.step(m, k * period, x, plan)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        step_cpu_ms.append((time.thread_time() - c0) * 1e3)
        x = np.concatenate((m.q_cmd, np.zeros(7)))
    return m, step_ms, step_cpu_ms


def bench_clearance(scenario, cloud, repeats: int = 20) -> dict:
    """The shaft clearance check of one plan against a capture (systems/rcm/cloud_clearance.py), ms:
    ``clearance_ms_p50`` the query over the samples verification checks (every clearance_every-th),
    ``clearance_build_ms`` the capture's occupancy (once per capture and clip pose), ``clearance_points`` its
    size, on the first typical target the planner reaches from Q_HOME."""
    from lapclip.diagrams.scenario import X_WR
    from lapclip.models.robot import Q_HOME, MakePandaPlant
    from lapclip.systems.operator.gate_core import PlanRequest
    from lapclip.systems.rcm.cloud_clearance import CloudClearance
    from lapclip.systems.rcm.planner import ClipPlanner

    plant, _, _ = MakePandaPlant()
    planner = ClipPlanner(plant, X_WR(scenario), scenario.planner)
    query = CloudClearance(X_WR(scenario), scenario.planner.cloud)
    for _, X in typical_targets(X_WR(scenario)):
        request = PlanRequest(1, "clip", Q_HOME, "cystic_duct", 0, X, cloud=cloud)
        t0 = time.perf_counter()
        capture = query.for_request(request)
        build_ms = (time.perf_counter() - t0) * 1e3
        plan = planner.plan_clip(Q_HOME, X)
        if plan.ok:
            break
    else:
        return {"clearance_ms_p50": None, "clearance_ms_p90": None}
    idx = np.arange(0, len(plan.t_s), planner.config.clearance_every)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        capture.plan_clearance(plan.q[idx], plan.R_WT[idx], plan.p_WT[idx])
        times.append((time.perf_counter() - t0) * 1e3)
    return {"clearance_ms_p50": float(np.percentile(times, 50)), "clearance_ms_p90": float(np.percentile(times, 90)),
            "clearance_build_ms": build_ms,
            "clearance_points": int(len(capture.occupancy.points_W)), "clearance_plan_samples": int(len(idx))}


def _ik_clip_pose(plant, X_WR: RigidTransform, p_WT: np.ndarray, tangent_W: np.ndarray, seeds) -> bool:
    """Independent check: does Drake's InverseKinematics find joint angles (within limits) that put the
    tip at p_WT, the shaft through the trocar (point-to-line distance <= 0.2 mm) and the vessel within
    10 deg of the jaw normal T_y (either sign: the jaws are symmetric)?"""
    from pydrake.multibody.inverse_kinematics import InverseKinematics
    from pydrake.solvers import Solve

    W = plant.world_frame()
    T = plant.GetFrameByName("clip_tip")
    S = plant.GetFrameByName("clip_shaft")
    p_WT = np.asarray(p_WT, float)
    t = np.asarray(tangent_W, float) / np.linalg.norm(tangent_W)
    for sign in (1.0, -1.0):
        for q0 in seeds:
            ik = InverseKinematics(plant)
            ik.AddPositionConstraint(T, np.zeros(3), W, p_WT - 2e-4, p_WT + 2e-4)
            ik.AddPointToLineDistanceConstraint(W, X_WR.translation(), S, np.zeros(3), np.array([0.0, 0.0, 1.0]),
                                                0.0, 2e-4)
            ik.AddAngleBetweenVectorsConstraint(T, np.array([0.0, 1.0, 0.0]), W, sign * t, 0.0, np.radians(10.0))
            prog = ik.get_mutable_prog()
            prog.SetInitialGuess(ik.q(), q0)
            if Solve(prog).is_success():
                return True
    return False


def sweep_targets(X_WR: RigidTransform | None = None):
    """Targets over the phantom workspace x vessel directions: 3 x 3 x 2 points about the bench phantom's
    target regions (P at W (0.55, 0, 0): x 0.57-0.63, y -0.02..0.02, z 0.025/0.04 m) x 4 in-plane vessel
    directions (0, 45, 90, 135 deg from W's x, descending 13 deg as the phantoms' vessels do).
    Yields (name, p_WT, tangent_W)."""
    for x in (0.57, 0.60, 0.63):
        for y in (-0.02, 0.0, 0.02):
            for z in (0.025, 0.04):
                for a in (0, 45, 90, 135):
                    r = np.radians(a)
                    t = np.array([np.cos(r), np.sin(r), -np.tan(np.radians(13.0))])
                    yield f"({x:.2f},{y:+.2f},{z:.3f}) {a:3d}deg", np.array([x, y, z]), t / np.linalg.norm(t)


def reachability_sweep(X_WR: RigidTransform | None = None, ik_seeds: int = 3) -> dict:
    """The planner against an independent IK (``lapclip bench``: reachability). For every sweep target the
    clip pose is X_WT with T_z along the line from the trocar and T_y the vessel direction made
    perpendicular to it (the localizer's clip_rotation); the planner plans it from Q_HOME. Returns
    {"targets", "ik_reachable", "planned", "planned_of_ik_reachable" (goal >= 0.99), "exact_spin" (plans
    with the jaw normal within 1 mrad of the vessel's), "plan_ms_p50", "plan_ms_p90", "failures": [...]}."""
    from lapclip.models.robot import Q_HOME, MakePandaPlant
    from lapclip.systems.localizer.targets import clip_rotation
    from lapclip.systems.rcm.planner import ClipPlanner

    X_WR = bench_trocar() if X_WR is None else X_WR
    plant, _, _ = MakePandaPlant()
    planner = ClipPlanner(plant, X_WR)
    rng = np.random.default_rng(0)
    seeds = [np.asarray(Q_HOME, float)] + [np.asarray(Q_HOME, float) + rng.normal(0, 0.3, 7)
                                           for _ in range(ik_seeds - 1)]
    n = n_ik = n_plan = n_plan_ik = n_exact = 0
    failures, ms = [], []
    for name, p, t in sweep_targets(X_WR):
        R, _ = clip_rotation(t, p - X_WR.translation())
        t0 = time.perf_counter()
        plan = planner.plan_clip(Q_HOME, RigidTransform(RotationMatrix(R), p))
        ms.append((time.perf_counter() - t0) * 1e3)
        n_exact += plan.ok and spin_offset_rad(plan.X_WT_target.rotation().matrix(), R) < 1e-3
        reachable = plan.ok or _ik_clip_pose(plant, X_WR, p, t, seeds)
        n += 1
        n_ik += reachable
        n_plan += plan.ok
        n_plan_ik += plan.ok and reachable
        if reachable and not plan.ok:
            failures.append({"target": name, "reason": plan.reason})
    return {"targets": n, "ik_reachable": n_ik, "planned": n_plan,
            "planned_of_ik_reachable": (n_plan_ik / n_ik) if n_ik else None, "exact_spin": n_exact,
            "plan_ms_p50": float(np.percentile(ms, 50)), "plan_ms_p90": float(np.percentile(ms, 90)),
            "failures": failures}


# Clip poses no joint configuration reaches with the shaft through the trocar at any spin within the
# planner's tolerance (jaws either way round), as (pan, tilt, spin, depth) in the trocar frame R: inside
# the ptsd limits, the shaft tilted towards the arm's base, shallow.
UNREACHABLE_PTSD = np.array([
    [-1.0, 0.0, 0.0, 0.08], [-1.0, 0.5, 0.0, 0.05], [-0.9, 0.0, -np.pi / 2, 0.12], [-0.8, 0.0, -2.44, 0.05],
])


def unreachable_targets(X_WR: RigidTransform | None = None) -> list[RigidTransform]:
    """X_WT of UNREACHABLE_PTSD through the trocar X_WR (default bench_trocar())."""
    from lapclip.systems.rcm.ptsd import ptsd_to_pose

    X_WR = bench_trocar() if X_WR is None else X_WR
    out = []
    for x in UNREACHABLE_PTSD:
        R_RT, p_RT = ptsd_to_pose(x)
        out.append(X_WR @ RigidTransform(RotationMatrix(R_RT), p_RT))
    return out


def spin_offset_rad(R_WT_reached: np.ndarray, R_WT_target: np.ndarray) -> float:
    """Angle (rad) between the reached and the requested jaw normal T_y, either sign (symmetric jaws)."""
    c = abs(float(np.asarray(R_WT_reached)[:, 1] @ np.asarray(R_WT_target)[:, 1]))
    return float(np.arccos(min(1.0, c)))


def plan_sweep(X_WR: RigidTransform | None = None, planner=None) -> dict:
    """The planner's speed and exactness over the reachability sweep's targets, from Q_HOME.

    Returns {"targets", "planned", "exact_spin" (plans whose jaw normal is within 1 mrad of the vessel's),
    "exact_spin_fraction", "plan_ms_p50", "plan_ms_p90", "plan_ms_max", "plan_cpu_ms_p50", "plan_cpu_ms_p90",
    "max_spin_offset_deg", "off_spin_offset_deg_p50" (median over the plans not at the exact spin),
    "refusal_ms_max" (the targets of UNREACHABLE_PTSD, each must be refused),
    "refusals": [{target, ok, reason, plan_ms}], "failures": [{target, reason}]} (wall-clock ms)."""
    from lapclip.models.robot import Q_HOME, MakePandaPlant
    from lapclip.systems.localizer.targets import clip_rotation
    from lapclip.systems.rcm.planner import ClipPlanner

    X_WR = bench_trocar() if X_WR is None else X_WR
    if planner is None:
        plant, _, _ = MakePandaPlant()
        planner = ClipPlanner(plant, X_WR)
    ms, cpu_ms, offsets, failures = [], [], [], []
    n = 0
    for name, p, t in sweep_targets(X_WR):
        R, _ = clip_rotation(t, p - X_WR.translation())
        t0, c0 = time.perf_counter(), time.thread_time()
        plan = planner.plan_clip(Q_HOME, RigidTransform(RotationMatrix(R), p))
        ms.append((time.perf_counter() - t0) * 1e3)
        cpu_ms.append((time.thread_time() - c0) * 1e3)
        n += 1
        if plan.ok:
            offsets.append(spin_offset_rad(plan.X_WT_target.rotation().matrix(), R))
        else:
            failures.append({"target": name, "reason": plan.reason})
    refusals = []
    for x, X in zip(UNREACHABLE_PTSD, unreachable_targets(X_WR)):
        t0 = time.perf_counter()
        plan = planner.plan_clip(Q_HOME, X)
        refusals.append({"target_ptsd": np.round(x, 3).tolist(), "ok": plan.ok, "reason": plan.reason,
                         "plan_ms": (time.perf_counter() - t0) * 1e3})
    exact = int(sum(o < 1e-3 for o in offsets))
    return {"targets": n, "planned": len(offsets), "exact_spin": exact,
            "exact_spin_fraction": exact / n if n else None,
            "plan_ms_p50": float(np.percentile(ms, 50)), "plan_ms_p90": float(np.percentile(ms, 90)),
            "plan_ms_max": float(np.max(ms)), "plan_cpu_ms_p50": float(np.percentile(cpu_ms, 50)),
            "plan_cpu_ms_p90": float(np.percentile(cpu_ms, 90)),
            "max_spin_offset_deg": float(np.degrees(max(offsets))) if offsets else None,
            "off_spin_offset_deg_p50": (float(np.degrees(np.median([o for o in offsets if o >= 1e-3])))
                                        if any(o >= 1e-3 for o in offsets) else None),
            "refusal_ms_max": max(r["plan_ms"] for r in refusals),
            "refusals": refusals, "failures": failures}
