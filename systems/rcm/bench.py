"""Speed figures of the RCM stage and the reachability check of typical clip targets.

``bench_rcm()`` measures, on the Sim bench layout (trocar frame from :func:`bench_trocar`):
- qp_solve_ms_p50: one RcmQp.solve (matrix assembly + osqp update + warm-started solve) on the
  sequence of problems of a real plan execution;
- controller_step_ms_p50: one RcmTracker.step (plant Jacobians from the cached context + QP + logic);
- plan_ms_p50: one ClipPlanner.plan_clip (ptsd path, diff-IK, toppra per phase, verification).
All are wall-clock medians; on a shared machine the ``*_cpu_ms_p50`` figures (this thread's CPU time)
show the cost without the other processes' share.
"""

from __future__ import annotations

from lapclip.diagrams.exitcodes import EXIT_USER_ERROR

import functools
import time

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix




@functools.lru_cache(maxsize=4)
def _bench_trocar(q_home: tuple, depth_m: float) -> RigidTransform:
    from lapclip.models.robot import MakePandaPlant

    plant, _, _ = MakePandaPlant()
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, np.array(q_home))
    X_WT = plant.GetFrameByName("clip_tip").CalcPoseInWorld(ctx)
    z = X_WT.rotation().matrix()[:, 2]
    x = np.array([1.0, 0.0, 0.0]) - z * z[0]
    x /= np.linalg.norm(x)
    R = np.column_stack((x, np.cross(z, x), z))
    return RigidTransform(RotationMatrix(R), X_WT.translation() - depth_m * z)


def bench_trocar(q_home=None, depth_m: float = 0.05) -> RigidTransform:
    """The Sim bench trocar frame R, derived from the home pose (models.robot.Q_HOME: the shaft passes
    through the trocar with the tip ``depth_m`` inside): R_z along the shaft into the body, R_x the
    world x axis made perpendicular to it. This follows the lead's bench layout (scenario ``trocar``)
    without a copy of its numbers: for p_WR = (0.60, 0, 0.24), RotX(pi) or p_WR = (0.64, 0, 0.24),
    RollPitchYaw(180, 12.7, 0) deg it gives that frame."""
    if q_home is None:
        from lapclip.models.robot import Q_HOME
        q_home = Q_HOME
    return _bench_trocar(tuple(float(v) for v in q_home), float(depth_m))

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
    """Plans each typical target from q_start (default Q_HOME); returns [{name, ok, reason, plan_ms}]."""
    X_WR = bench_trocar() if X_WR is None else X_WR
    from lapclip.models.robot import MakePandaPlant, Q_HOME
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
                     "duration_s": plan.duration_s})
    return rows


def bench_rcm(repeats: int = 3, steps: int = 3000) -> dict:
    """{qp_solve_ms_p50, controller_step_ms_p50, plan_ms_p50, ...} on the Sim bench (see module doc).

    Args:
        repeats: plans per reachable typical target.
        steps: controller steps timed (at 1 kHz: seconds of plan execution x 1000).
    """
    from lapclip.models.robot import MakePandaPlant, Q_HOME
    from lapclip.systems.rcm.controller import ControllerMemory, RcmTracker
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
    # Controller: step through the first plan with an ideal position follower, timing each step and
    # recording each QP's inputs.
    cplant, _, _ = MakePandaPlant()
    tracker = RcmTracker(cplant, X_WR.translation())
    plan = plans[0]
    m = ControllerMemory()
    x = np.concatenate((Q_HOME, np.zeros(7)))
    period = tracker.config.period_s
    qp_inputs = []
    orig_solve = tracker.qp.solve

    def recording_solve(*args, **kwargs):
        qp_inputs.append((args, kwargs))
        return orig_solve(*args, **kwargs)

    tracker.qp.solve = recording_solve
    step_ms, step_cpu_ms = [], []
    for k in range(min(steps, int(plan.duration_s / period))):
        t0, c0 = time.perf_counter(), time.thread_time()
        tracker.step(m, k * period, x, plan)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        step_cpu_ms.append((time.thread_time() - c0) * 1e3)
        x = np.concatenate((m.q_cmd, np.zeros(7)))
    tracker.qp.solve = orig_solve
    out["controller_step_ms_p50"] = float(np.percentile(step_ms[10:], 50))
    out["controller_step_ms_p90"] = float(np.percentile(step_ms[10:], 90))
    out["controller_step_cpu_ms_p50"] = float(np.percentile(step_cpu_ms[10:], 50))
    qp_ms, osqp_iter = [], []
    for args, kwargs in qp_inputs:
        t0 = time.perf_counter()
        orig_solve(*args, **kwargs)
        qp_ms.append((time.perf_counter() - t0) * 1e3)
        osqp_iter.append(tracker.qp.last_iter)
    out["qp_solve_ms_p50"] = float(np.percentile(qp_ms[10:], 50))
    out["qp_osqp_iterations_p50"] = float(np.percentile(osqp_iter, 50))
    out["controller_final_mode"] = m.mode
    return out


def add_reach_arguments(parser) -> None:
    """Arguments of ``lapclip reach``: plans the typical clip targets of the Sim bench from Q_HOME."""
    parser.add_argument("--json", metavar="OUT", default=None, help="also write the table as JSON")


def run_reach(args) -> int:
    """``lapclip reach``: prints which typical targets are reachable through the trocar; exit 0 when
    at least one per jaw orientation is, else 1."""
    import json
    import sys

    rows = reachability_report()
    for r in rows:
        mark = "ok  " if r["ok"] else "FAIL"
        print(f"{mark} {r['name']:<36} {r['plan_ms']:6.1f} ms  {r['duration_s']:5.2f} s  {r['reason']}")
    if args.json:
        try:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)
        except OSError as exc:
            print(f"error: cannot write {args.json}: {exc.strerror}", file=sys.stderr)
            return EXIT_USER_ERROR
    return 0 if all(any(r["ok"] for r in rows if r["name"].endswith(a)) for a in ("x", "y")) else 3


if __name__ == "__main__":   # pragma: no cover - manual run
    import json

    print(json.dumps(bench_rcm(), indent=1))
    for row in reachability_report():
        print(row)
