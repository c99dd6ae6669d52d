"""Plans that fail and the verification of every plan (docs/reference/rcm-math.md; the planner: planner.py).

:func:`failed_plan` is the empty Plan with ``ok=False`` that every refusal returns; :func:`verify_plan`
samples a time-scaled joint path against the true joint limits, the RCM tolerance and the scene
clearance and says which check failed first; :func:`ptsd_limits_from_config` turns the planner's limits
into ptsd bounds. SI units: rad, m, s.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.rcm.config import PlannerConfig
from lapclip.systems.rcm.ptsd import PtsdLimits
from lapclip.systems.types import Plan

SceneQuery = Callable[[np.ndarray], float]


def ptsd_limits_from_config(config: PlannerConfig) -> PtsdLimits:
    """PtsdLimits (spin unlimited: joint 7's limits are checked on the joint path)."""
    lim = config.limits
    return PtsdLimits(pan_min=-lim.pan_max, pan_max=lim.pan_max, tilt_min=-lim.tilt_max,
                      tilt_max=lim.tilt_max, spin_min=-np.inf, spin_max=np.inf,
                      depth_min=lim.depth_min, depth_max=lim.depth_max)


def failed_plan(reason: str, X_WT_target=None, vessel: str = "", index: int = -1,
                plan_id: str = "") -> Plan:
    """An empty Plan with ok=False (shapes: t_s (0,), q (0, 7), p_WT (0, 3), R_WT (0, 3, 3))."""
    return Plan(plan_id=plan_id or "rejected", vessel=vessel, index=index,
                X_WT_target=X_WT_target if isinstance(X_WT_target, RigidTransform) else RigidTransform(),
                t_s=np.zeros(0), q=np.zeros((0, 7)), p_WT=np.zeros((0, 3)), R_WT=np.zeros((0, 3, 3)),
                phase=np.zeros(0, dtype=object), t_insert_end_s=float("nan"), duration_s=0.0,
                ok=False, reason=reason, verification={})


def verify_plan(kin, limits, config: PlannerConfig, t_s, Q, Qd, Qdd, phase, X_reached: RigidTransform,
                p_tissue, scene_query: SceneQuery | None, vessel: str, index: int, plan_id: str,
                t_end: float) -> Plan:
    """The Plan of a sampled joint path, verified against the true limits, the RCM tolerance and the scene.

    Args:
        kin: RcmKinematics of the arm (tip pose and RCM error per sample), or BatchKinematics (all at once).
        limits: q_min, q_max (rad), v_max (rad/s), a_max (rad/s^2), (7,) each.
        config: PlannerConfig (RCM tolerance, near-tissue distance, clearances).
        t_s: (K,) sample times, s. Q, Qd, Qdd: (K, 7) joint positions, velocities, accelerations.
        phase: (K,) phase name per sample. X_reached: the tip pose the plan ends at.
        p_tissue: (3,) the point near which the tip speed limit is lower, m (W).
        scene_query: optional q -> shaft clearance (m), or an object with ``plan_clearance(Q, R_WT, p_WT)``
            (the capture's occupancy, cloud_clearance.py), which also says where. t_end: the plan's
            t_insert_end_s, s.
    Returns:
        The Plan; ``ok`` False and ``reason`` the first check that failed (joint limit, velocity,
        acceleration, RCM error, collision), ``verification`` the figures.
    """
    c = config
    lim = limits
    K = len(t_s)
    p_WT = np.zeros((K, 3))
    R_WT = np.zeros((K, 3, 3))
    rcm = np.zeros(K)
    if hasattr(kin, "tip_poses"):          # BatchKinematics: all samples in one call
        R_WT[:], p_WT[:], rcm[:] = kin.tip_poses(Q)
    else:
        for k in range(K):
            R_WT[k], p_WT[k], rcm[k] = kin.tip_and_rcm(Q[k])
    # The last sample is the exact clip pose (its joint solution is within ik_tol of it).
    p_WT[-1] = X_reached.translation()
    R_WT[-1] = X_reached.rotation().matrix()
    margin = np.minimum(Q - lim.q_min, lim.q_max - Q)
    ver = {
        "n_samples": K,
        "duration_s": float(t_s[-1]),
        "min_joint_limit_margin_rad": float(margin.min()),
        "max_velocity_ratio": float(np.max(np.abs(Qd) / lim.v_max)),
        "max_acceleration_ratio": float(np.max(np.abs(Qdd) / lim.a_max)),
        "max_rcm_error_m": float(rcm.max()),
        "max_tip_speed_m_s": float(np.max(np.linalg.norm(np.diff(p_WT, axis=0), axis=1)
                                          / np.maximum(np.diff(t_s), 1e-9))) if K > 1 else 0.0,
        "min_clearance_m": float("nan"),
    }
    if K > 1:
        sp = np.linalg.norm(np.diff(p_WT, axis=0), axis=1) / np.maximum(np.diff(t_s), 1e-9)
        near = np.linalg.norm(p_WT[1:] - p_tissue, axis=1) < c.near_tissue_m
        ver["max_tip_speed_near_tissue_m_s"] = float(sp[near].max()) if np.any(near) else 0.0
    # A measured start a little off the trocar (a real arm, which holds its pose to a few mrad; at most
    # max_start_rcm_error_m, checked before planning) is corrected within the first phase: the RCM
    # error there may not exceed the start's own, and everywhere after it must be within tolerance.
    rcm_bound = np.full(K, c.max_rcm_error_m)
    first = np.asarray(phase) == phase[0]
    rcm_bound[first] = max(c.max_rcm_error_m, float(rcm[0]) + 1e-5)
    reason = ""
    if ver["min_joint_limit_margin_rad"] < 0.0:
        k, j = np.unravel_index(np.argmin(margin), margin.shape)
        reason = f"joint limit exceeded: panda_joint{j + 1} at t = {t_s[k]:.2f} s ({phase[k]})"
    elif ver["max_velocity_ratio"] > 1.0:
        k, j = np.unravel_index(np.argmax(np.abs(Qd) / lim.v_max), Qd.shape)
        reason = (f"joint velocity limit exceeded: panda_joint{j + 1} at {ver['max_velocity_ratio']:.2f}x "
                  f"at t = {t_s[k]:.2f} s ({phase[k]})")
    elif ver["max_acceleration_ratio"] > 1.0:
        k, j = np.unravel_index(np.argmax(np.abs(Qdd) / lim.a_max), Qdd.shape)
        reason = (f"joint acceleration limit exceeded: panda_joint{j + 1} at "
                  f"{ver['max_acceleration_ratio']:.2f}x at t = {t_s[k]:.2f} s ({phase[k]})")
    elif np.any(rcm > rcm_bound):
        k = int(np.argmax(rcm - rcm_bound))
        reason = (f"RCM error {rcm[k] * 1e3:.2f} mm > {rcm_bound[k] * 1e3:.2f} mm at "
                  f"t = {t_s[k]:.2f} s ({phase[k]})")
    if not reason and scene_query is not None:
        idx = sorted(set(range(0, K, max(1, c.clearance_every))) | {K - 1})
        if hasattr(scene_query, "plan_clearance"):
            reason = _check_plan_clearance(scene_query, c, idx, t_s, Q, R_WT, p_WT, phase, ver)
        else:
            d_min, k_min = np.inf, 0
            for k in idx:
                d = float(scene_query(Q[k]))
                if not np.isfinite(d):
                    d = -np.inf
                if d < d_min:
                    d_min, k_min = d, k
            ver["min_clearance_m"] = d_min
            if d_min < c.min_clearance_m:
                reason = (f"collision: shaft clearance {d_min * 1e3:.1f} mm < {c.min_clearance_m * 1e3:.1f} mm "
                          f"at t = {t_s[k_min]:.2f} s ({phase[k_min]})")
    return Plan(plan_id=plan_id, vessel=vessel, index=index, X_WT_target=X_reached, t_s=t_s, q=Q,
                p_WT=p_WT, R_WT=R_WT, phase=phase, t_insert_end_s=float(t_end),
                duration_s=float(t_s[-1]), ok=not reason, reason=reason, verification=ver)


def _check_plan_clearance(query, c: PlannerConfig, idx, t_s, Q, R_WT, p_WT, phase, ver: dict) -> str:
    """Runs a scene query with ``plan_clearance(Q, R_WT, p_WT)`` (cloud_clearance.CaptureClearance) on the
    samples ``idx``; records the figure, where it occurs and the check beside it in ``ver``; returns the
    refusal ("" when clear)."""
    idx = np.asarray(idx, int)
    found = query.plan_clearance(Q[idx], R_WT[idx], p_WT[idx])
    d, k = float(found["clearance_m"]), int(idx[int(found.get("k", 0))])
    ver.update(min_clearance_m=d, clearance_source=found.get("source", ""), min_clearance_t_s=float(t_s[k]),
               min_clearance_phase=str(phase[k]))
    for key in ("p_W", "obstacle_W", "behind_tip_m"):
        if found.get(key) is not None:
            ver[f"min_clearance_{key}"] = found[key]
    if "check_clearance_m" in found:
        ver["check_clearance_m"] = float(found["check_clearance_m"])
    if found.get("refusal"):
        return f"clearance not verified: {found['refusal']}"
    if d >= c.min_clearance_m:
        return ""
    where = ""
    if found.get("p_W") is not None:
        p = np.asarray(found["p_W"]) * 1e3
        where = (f", {found['behind_tip_m'] * 1e3:.0f} mm behind the tip, at ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) "
                 "mm in W")
    return (f"collision: shaft clearance {d * 1e3:.1f} mm < {c.min_clearance_m * 1e3:.1f} mm from the "
            f"{found.get('source', 'scene')} at t = {t_s[k]:.2f} s ({phase[k]}){where}")
