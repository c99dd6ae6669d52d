"""Clip motion planning through the trocar: ptsd path -> joint path (RCM diff-IK) -> toppra -> verification.

A clip motion has three phases (seed paper): approach (pan/tilt onto the target's line through the
trocar, depth to the waypoint ``standoff_m`` = 2.3 cm short of the target), align (spin about the shaft
at the waypoint, so the jaws straddle the vessel before insertion), insert (along the shaft to the
target). Each phase is a straight line in ptsd space, so every intermediate pose respects the RCM; it is
mapped to joint space by iterating the same QP as the controller, time-parameterized with toppra (start
and end at rest, joint velocity/acceleration limits with a margin, a tip speed limit that is lower near
tissue), and then verified by sampling against the true limits, the RCM tolerance and the scene
clearance. A plan that fails has ``ok=False`` and the reason; the controller refuses it.

Bad input never raises: it gives a Plan with ``ok=False`` and a one-line reason.
"""

from __future__ import annotations

import hashlib
import logging
import math

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.systems.geometry import rot_z
from lapclip.systems.rcm.config import PlannerConfig
from lapclip.systems.rcm.kinematics import RcmKinematics, rotation_error
from lapclip.systems.rcm.paths import joint_limit_constraints, sample_ptsd_line, time_scale_phase
from lapclip.systems.rcm.plan_checks import SceneQuery, failed_plan, ptsd_limits_from_config, verify_plan
from lapclip.systems.rcm.ptsd import pose_to_ptsd, ptsd_to_pose, wrap_angle
from lapclip.systems.rcm.qp import RcmQp
from lapclip.systems.types import Plan

log = logging.getLogger(__name__)


class ClipPlanner:
    """Plans clip and retraction motions for one arm + trocar.

    Args:
        plant: finalized MultibodyPlant with the Panda + clip applier only (the controller's own plant).
        X_WR: RCM / trocar frame R in W (R_z points into the body).
        config: PlannerConfig.
        limits: PandaLimits-like object with q_min, q_max, v_max, a_max (7,) arrays.
    """

    def __init__(self, plant, X_WR: RigidTransform, config: PlannerConfig | None = None, limits=None):
        if limits is None:
            from lapclip.models.robot import PandaLimits
            limits = PandaLimits()
        self.config = config or PlannerConfig()
        self.limits = limits
        self.kin = RcmKinematics(plant, X_WR.translation())
        self.X_WR = X_WR
        self.R_WR = X_WR.rotation().matrix()
        self.p_WR = X_WR.translation().copy()
        self.ik_qp = self._make_ik_qp()
        self.ptsd_limits = ptsd_limits_from_config(self.config)
        self._q_centre = 0.5 * (np.asarray(limits.q_min) + np.asarray(limits.q_max))
        self._toppra_limits = None
        self._count = 0
        self._clip_plans: list[Plan] = []   # recent verified clip plans: a retraction may go back their way

    def _make_ik_qp(self) -> RcmQp:
        # Planning QP: unit step (dt = 1), a trust region of 0.3 rad per iteration, full RCM correction.
        c, lim = self.config, self.limits
        return RcmQp(np.asarray(lim.q_min) + c.joint_limit_margin_rad,
                     np.asarray(lim.q_max) - c.joint_limit_margin_rad, np.full(7, 0.3), dt=1.0,
                     task_weight=c.qp.task_weight, eps=1e-8, centring_weight=c.ik_centring_weight,
                     centring_gain=c.ik_centring_gain, rcm_gain=1.0, eps_abs=1e-9, eps_rel=1e-9,
                     max_iter=400)

    def _reset_ik(self):
        """A fresh OSQP workspace per plan, so a plan does not depend on the previous one (warm start,
        adapted rho): plans are deterministic given their inputs."""
        q_min, q_max = self.ik_qp.q_min, self.ik_qp.q_max
        self.ik_qp = self._make_ik_qp()
        self.ik_qp.q_min, self.ik_qp.q_max = q_min, q_max

    # ----------------------------------------------------------------------------------------- helpers
    def ptsd_of(self, R_WT: np.ndarray, p_WT: np.ndarray, ptsd_ref=None):
        """(ptsd (4,), shaft misalignment rad) of a tip pose in W."""
        return pose_to_ptsd(self.R_WR.T @ R_WT, self.R_WR.T @ (np.asarray(p_WT) - self.p_WR),
                            ptsd_ref=ptsd_ref)

    def pose_of(self, ptsd: np.ndarray):
        """(R_WT (3, 3), p_WT (3,)) of a ptsd."""
        R_RT, p_RT = ptsd_to_pose(ptsd)
        return self.R_WR @ R_RT, self.p_WR + self.R_WR @ p_RT

    def ik_to_pose(self, q: np.ndarray, R_WTd: np.ndarray, p_WTd: np.ndarray, *, q_nominal=None,
                   centring_iterations: int = 2, iterations: int | None = None):
        """Iterated RCM diff-IK from q to a tip pose; returns (q, position error m, rotation error rad,
        RCM error m). The redundancy is pulled towards ``q_nominal`` (default: the middle of the joint
        ranges) on the first ``centring_iterations`` steps."""
        c = self.config
        q_mid = self._q_centre if q_nominal is None else q_nominal
        for it in range(c.ik_iterations if iterations is None else iterations):
            st = self.kin.evaluate(q)
            e_R = rotation_error(st.R_WT, R_WTd)
            e_p = p_WTd - st.p_WT
            if (np.linalg.norm(e_p) < c.ik_tol_m and np.linalg.norm(e_R) < c.ik_tol_rad
                    and st.rcm_error < 0.1 * c.ik_tol_m):
                return q, float(np.linalg.norm(e_p)), float(np.linalg.norm(e_R)), st.rcm_error
            # Centring (null-space use of the redundant DoF) on the first steps, then polish without it.
            w_c = None if it < centring_iterations else 0.0
            v, _ = self.ik_qp.solve(st.J_T, np.concatenate((e_R, e_p)), st.J_P, st.B, st.e_W, q,
                                    q_nominal=q_mid, centring_weight=w_c)
            if v is None:
                break
            q = q + v
        st = self.kin.evaluate(q)
        return (q, float(np.linalg.norm(p_WTd - st.p_WT)),
                float(np.linalg.norm(rotation_error(st.R_WT, R_WTd))), st.rcm_error)

    # ----------------------------------------------------------------------------------------- planning
    def _validate_start(self, q_start):
        q_start = np.asarray(q_start, float).reshape(-1)
        if q_start.shape != (7,) or not np.all(np.isfinite(q_start)):
            return None, None, "start configuration must be 7 finite joint positions"
        lim = self.limits
        if np.any(q_start < lim.q_min) or np.any(q_start > lim.q_max):
            j = int(np.argmax(np.maximum(lim.q_min - q_start, q_start - lim.q_max)))
            return None, None, f"start configuration outside the joint limits (panda_joint{j + 1})"
        st = self.kin.evaluate(q_start)
        if st.rcm_error > self.config.max_start_rcm_error_m:
            return None, None, (f"start pose does not pass through the trocar "
                                f"(RCM error {st.rcm_error * 1e3:.2f} mm)")
        ptsd0, _ = self.ptsd_of(st.R_WT, st.p_WT)
        return q_start, ptsd0, ""

    def plan_clip(self, q_start, X_WT_target: RigidTransform, scene_query: SceneQuery | None = None, *,
                  vessel: str = "", index: int = -1, jaw_symmetric: bool = True) -> Plan:
        """Approach / align / insert plan from q_start (7,) to the clip pose X_WT_target.

        With ``jaw_symmetric`` the clip pose rotated by pi about T_z (same clip, jaws swapped) is used
        when it needs less spin. The returned plan's X_WT_target is the pose actually reached.
        """
        try:
            return self._plan_clip(q_start, X_WT_target, scene_query, vessel, index, jaw_symmetric)
        except Exception as exc:   # a planner bug must not reach the robot as an exception
            log.exception("plan_clip failed")
            return failed_plan(f"planner error: {exc}", X_WT_target, vessel, index)

    def _plan_clip(self, q_start, X_WT_target, scene_query, vessel, index, jaw_symmetric):
        c = self.config
        if not isinstance(X_WT_target, RigidTransform):
            return failed_plan("target pose must be a RigidTransform", None, vessel, index)
        M = X_WT_target.GetAsMatrix4()
        if not np.all(np.isfinite(M)):
            return failed_plan("target pose has NaN entries (no target found?)", X_WT_target, vessel, index)
        q0, ptsd0, why = self._validate_start(q_start)
        if why:
            return failed_plan(why, X_WT_target, vessel, index)
        R_WTt = M[:3, :3]
        p_WTt = M[:3, 3]
        p_RT = self.R_WR.T @ (p_WTt - self.p_WR)
        if p_RT[2] <= 1e-3:
            return failed_plan(f"target behind the trocar ({p_RT[2] * 1e3:.1f} mm along the insertion "
                               "axis)", X_WT_target, vessel, index)
        ptsd_t, mis = self.ptsd_of(R_WTt, p_WTt, ptsd_ref=ptsd0)
        if mis > c.max_target_misalignment_rad:
            return failed_plan(f"target shaft direction {math.degrees(mis):.1f} deg off the line through "
                               f"the trocar (max {math.degrees(c.max_target_misalignment_rad):.1f} deg)",
                               X_WT_target, vessel, index)
        # The jaws are symmetric: the pose turned by pi about T_z places the same clip. Spins that
        # differ by 2 pi are the same pose reached by a different winding of the wrist. Candidates, in
        # order of the rotation they need: each spin with the align phase at the waypoint (the paper's
        # order), then with the spin spread over the approach, then with the spin first; then the same
        # with the spin off by up to spin_tolerance_rad. The first verified plan wins; otherwise the
        # first motion that only the scene's clearance refused is reported (where the shaft would meet
        # what was seen), else the first failure.
        bases = [ptsd_t[2]] + ([wrap_angle(ptsd_t[2] + np.pi, ptsd0[2])] if jaw_symmetric else [])
        spins = sorted({round(b + k * 2 * np.pi, 12) for b in bases for k in (-1, 0, 1)},
                       key=lambda a: abs(a - ptsd0[2]))
        spins = [a for a in spins if abs(a - ptsd0[2]) <= 1.5 * np.pi] or spins[:1]
        tol = max(0.0, float(c.spin_tolerance_rad))
        offsets = [0.0] + [o for d in (0.5 * tol, tol) for o in (-d, d) if d > 0]
        first_failure = blocked = None
        candidates = [(order, spin, off) for off in offsets for order in ("paper", "spin_in_approach", "spin_first")
                      for spin in spins]
        for order, spin, off in candidates:
            spin = spin + off
            ptsd_s = ptsd_t.copy()
            ptsd_s[2] = spin
            plan = self._plan_with_spin(q0, ptsd0, ptsd_s, scene_query, vessel, index, X_WT_target,
                                        order=order)
            if plan.ok:
                # The tool must also be able to back out from where this plan ends: a clip plan
                # whose retraction is infeasible would leave the jaws at the vessel.
                self._clip_plans = (self._clip_plans + [plan])[-8:]
                back = self.plan_retract(plan.q[-1], scene_query, vessel=vessel, index=index)
                if back.ok:
                    return plan
                plan = failed_plan(f"no retraction from this clip pose: {back.reason}", X_WT_target, vessel,
                                   index, plan.plan_id)
            first_failure = first_failure or plan
            if blocked is None and plan.reason.startswith(("collision:", "clearance not verified:")):
                blocked = plan
        return blocked or first_failure

    def _plan_with_spin(self, q0, ptsd0, ptsd_t, scene_query, vessel, index, X_WT_target, *,
                        order: str = "paper") -> Plan:
        c = self.config
        ptsd_w = ptsd_t.copy()
        ptsd_w[3] -= c.standoff_m
        for name, x in (("target", ptsd_t), ("waypoint", ptsd_w)):
            why = self.ptsd_limits.violation(x)
            if why:
                return failed_plan(f"{name} beyond the ptsd limits: {why}", X_WT_target, vessel, index)
        # The order of the motions: "paper": pan/tilt to the waypoint (approach), then the spin there
        # (align), then the insertion; "spin_in_approach": the spin spread over the approach;
        # "spin_first": the spin where the tool is (shallower, where the arm has more room), then the
        # pan/tilt and depth to the waypoint, then the insertion.
        if order == "spin_first":
            ptsd_s = ptsd0.copy()
            ptsd_s[2] = ptsd_w[2]
            phases = [("align", ptsd0, ptsd_s), ("approach", ptsd_s, ptsd_w), ("insert", ptsd_w, ptsd_t)]
        else:
            ptsd_a = ptsd_w.copy()
            if order == "paper":
                ptsd_a[2] = ptsd0[2]
            phases = [("approach", ptsd0, ptsd_a), ("align", ptsd_a, ptsd_w), ("insert", ptsd_w, ptsd_t)]
        R_reached, p_reached = self.pose_of(ptsd_t)
        X_reached = RigidTransform(RotationMatrix(R_reached), p_reached)
        plan_id = self._plan_id("clip", vessel, index, q0, ptsd_t)
        return self._plan_phases(q0, phases, p_reached, X_reached, scene_query, vessel, index, plan_id,
                                 insert_end=True)

    def plan_retract(self, q_start, scene_query: SceneQuery | None = None, *, vessel: str = "",
                     index: int = -1, depth_m: float | None = None) -> Plan:
        """Retraction along the shaft from q_start (7,) to ``depth_m`` (default config.retract_depth_m)
        beyond the trocar, pan/tilt/spin held; the near-tissue speed limit applies at the start."""
        try:
            c = self.config
            q0, ptsd0, why = self._validate_start(q_start)
            if why:
                return failed_plan(why, None, vessel, index)
            ptsd_e = ptsd0.copy()
            ptsd_e[3] = c.retract_depth_m if depth_m is None else float(depth_m)
            if not np.isfinite(ptsd_e[3]):
                return failed_plan("retraction depth must be finite", None, vessel, index)
            if ptsd_e[3] > ptsd0[3]:
                return failed_plan(f"retraction depth {ptsd_e[3] * 1e3:.1f} mm is deeper than the tip "
                                   f"({ptsd0[3] * 1e3:.1f} mm)", None, vessel, index)
            why = self.ptsd_limits.violation(ptsd_e)
            if why:
                return failed_plan(f"retraction beyond the ptsd limits: {why}", None, vessel, index)
            R_e, p_e = self.pose_of(ptsd_e)
            _, p_tissue = self.pose_of(ptsd0)
            plan_id = self._plan_id("retract", vessel, index, q0, ptsd_e)
            plan = self._plan_phases(q0, [("retract", ptsd0, ptsd_e)], p_tissue,
                                     RigidTransform(RotationMatrix(R_e), p_e), scene_query, vessel, index,
                                     plan_id, insert_end=False)
            if not plan.ok:
                # Straight out along the shaft runs into a joint limit from here: go back the way a clip
                # plan that ended here came (its verified path, reversed), to where it started, shallower.
                for last in reversed(self._clip_plans):
                    if len(last.q) > 1 and float(np.max(np.abs(last.q[-1] - q0))) < 0.02:
                        back = self._reversed_retraction(last, scene_query, vessel, index)
                        if back.ok:
                            return back
            return plan
        except Exception as exc:
            log.exception("plan_retract failed")
            return failed_plan(f"planner error: {exc}", None, vessel, index)

    def _reversed_retraction(self, clip_plan: Plan, scene_query, vessel, index) -> Plan:
        """The clip plan's joint path backwards in time, as a retraction (verified like any plan)."""
        t = np.asarray(clip_plan.t_s, float)
        t_r = t[-1] - t[::-1]
        Q = np.asarray(clip_plan.q, float)[::-1].copy()
        Qd = np.gradient(Q, t_r, axis=0)
        Qdd = np.gradient(Qd, t_r, axis=0)
        phase = np.full(len(t_r), "retract", dtype=object)
        X_end = RigidTransform(RotationMatrix(np.asarray(clip_plan.R_WT[0])), np.asarray(clip_plan.p_WT[0]))
        ptsd_end, _ = self.ptsd_of(np.asarray(clip_plan.R_WT[0]), np.asarray(clip_plan.p_WT[0]))
        plan_id = self._plan_id("retract", vessel, index, Q[0], ptsd_end)
        plan = self._verify(t_r, Q, Qd, Qdd, phase, X_end, np.asarray(clip_plan.p_WT[-1]), scene_query, vessel,
                            index, plan_id, float(t_r[-1]))
        plan.verification["reversed_clip_plan"] = clip_plan.plan_id
        return plan

    def _plan_id(self, kind, vessel, index, q0, ptsd_end) -> str:
        """Unique per planning call (a counter), plus a hash of the inputs: re-planning the same motion
        gives a new id, so a controller that refused or finished the old one accepts it."""
        self._count += 1
        h = hashlib.sha1(np.concatenate((q0, ptsd_end)).round(7).tobytes()).hexdigest()[:8]
        return f"{kind}-{vessel or 'target'}-{index}-{self._count}-{h}"

    def _track(self, q, samples, name, goal=None):
        """Joint path along ptsd samples by diff-IK from q. With ``goal`` (a joint solution of the last
        sample's pose) the redundancy is pulled, at every sample, towards the straight joint-space line
        from q to goal. Returns (qs (N, 7), tip positions (N, 3), failure reason or '', max tip error)."""
        c = self.config
        q_start = np.asarray(q, float)
        qs = [q_start]
        p_path = [self.pose_of(samples[0])[1]]
        max_err = 0.0
        n = len(samples) - 1
        for i, x in enumerate(samples[1:], start=1):
            R_d, p_d = self.pose_of(x)
            q_prev = q
            if goal is None:
                q, e_p, e_R, e_rcm = self.ik_to_pose(q, R_d, p_d)
            else:
                nominal = q_start + (i / n) * (goal - q_start)
                q, e_p, e_R, e_rcm = self.ik_to_pose(q, R_d, p_d, q_nominal=nominal,
                                                     centring_iterations=c.ik_iterations // 2)
            jump = float(np.max(np.abs(q - q_prev)))
            if jump > c.max_joint_step_rad:
                return None, None, (f"unreachable: the joint path jumps {math.degrees(jump):.0f} deg in the "
                                    f"{name} phase at depth {x[3] * 1e3:.1f} mm (joint limits force a "
                                    "configuration change)"), max_err
            max_err = max(max_err, e_p)
            if e_p > c.max_path_error_m or e_R > 10 * c.ik_tol_rad or e_rcm > 0.2 * c.max_rcm_error_m:
                return None, None, (f"unreachable: {name} pose at depth {x[3] * 1e3:.1f} mm has no joint "
                                    f"solution through the trocar (tip error {e_p * 1e3:.2f} mm, "
                                    f"RCM {e_rcm * 1e3:.2f} mm)"), max_err
            qs.append(q)
            p_path.append(p_d)
        return np.array(qs), np.array(p_path), "", max_err

    def _goal_configurations(self, q, ptsd_end, n_seeds: int = 12) -> list[np.ndarray]:
        """Distinct joint solutions of a ptsd pose (diff-IK from seeds around q and the joint-range
        middle; deterministic), nearest to q first."""
        c = self.config
        lim = self.limits
        R_d, p_d = self.pose_of(ptsd_end)
        rng = np.random.default_rng(12345)
        seeds = [np.asarray(q, float), self._q_centre.copy()]
        seeds += [np.clip(q + rng.normal(0.0, 0.6, 7), lim.q_min, lim.q_max) for _ in range(n_seeds - 2)]
        found: list[np.ndarray] = []
        for seed in seeds:
            g, e_p, e_R, e_rcm = self.ik_to_pose(seed, R_d, p_d, q_nominal=seed, centring_iterations=5,
                                                 iterations=3 * c.ik_iterations)
            if e_p > 0.5 * c.max_path_error_m or e_R > 10 * c.ik_tol_rad or e_rcm > 0.1 * c.max_rcm_error_m:
                continue
            if np.any(g < lim.q_min) or np.any(g > lim.q_max):
                continue
            if all(np.max(np.abs(g - f)) > 0.05 for f in found):
                found.append(g)
        return sorted(found, key=lambda g: float(np.max(np.abs(g - q))))

    def _plan_phases(self, q0, phases, p_tissue, X_reached, scene_query, vessel, index, plan_id,
                     insert_end: bool) -> Plan:
        c = self.config
        self._reset_ik()
        if self._toppra_limits is None:     # built once: their constructors format long strings
            self._toppra_limits = joint_limit_constraints(self.limits, c)
        q = q0
        t_all, q_all, qd_all, qdd_all, ph_all = [], [], [], [], []
        t_offset = 0.0
        t_insert_end = float("nan")
        max_ik_err = 0.0
        for name, a, b in phases:
            samples = sample_ptsd_line(a, b, c)
            if np.max(np.abs(b - a)) < 1e-9:
                continue
            qs, p_path, why, err = self._track(q, samples, name)
            if why:
                # The redundancy followed from the start ran into a joint limit (a jump) or lost the
                # pose: steer it instead towards each other joint solution of the phase's end pose.
                for goal in self._goal_configurations(q, samples[-1]):
                    qs, p_path, why2, err = self._track(q, samples, name, goal=goal)
                    if not why2:
                        why = ""
                        break
            if why:
                return failed_plan(why, X_reached, vessel, index, plan_id)
            max_ik_err = max(max_ik_err, err)
            q = qs[-1]
            traj = time_scale_phase(qs, p_path, a, b, p_tissue, c, self._toppra_limits)
            if traj is None:
                return failed_plan(f"toppra found no time scaling for the {name} phase", X_reached,
                                   vessel, index, plan_id)
            dur = float(traj.duration)
            n_t = max(2, int(math.ceil(dur / c.sample_dt)) + 1)
            ts = np.linspace(0.0, dur, n_t)
            first = 0 if not t_all else 1
            t_all.append(ts[first:] + t_offset)
            q_all.append(traj(ts)[first:])
            qd_all.append(traj(ts, 1)[first:])
            qdd_all.append(traj(ts, 2)[first:])
            ph_all.append(np.full(n_t - first, name, dtype=object))
            t_offset += dur
            q = qs[-1]
            if name == "insert":
                t_insert_end = t_offset
        if not t_all:
            return failed_plan("already at the target: nothing to plan", X_reached, vessel, index, plan_id)
        t_s = np.concatenate(t_all)
        Q = np.concatenate(q_all)
        Qd = np.concatenate(qd_all)
        Qdd = np.concatenate(qdd_all)
        phase = np.concatenate(ph_all)
        # Pin the first and last samples to the exact joint waypoints (toppra's spline ends there).
        Q[0] = q0
        Q[-1] = q
        plan = self._verify(t_s, Q, Qd, Qdd, phase, X_reached, p_tissue, scene_query, vessel, index,
                            plan_id, t_insert_end if insert_end else t_offset)
        plan.verification["ik_max_error_m"] = max_ik_err
        return plan

    def _verify(self, t_s, Q, Qd, Qdd, phase, X_reached, p_tissue, scene_query, vessel, index, plan_id,
                t_end) -> Plan:
        return verify_plan(self.kin, self.limits, self.config, t_s, Q, Qd, Qdd, phase, X_reached, p_tissue,
                           scene_query, vessel, index, plan_id, t_end)


def plan_clip(plant_or_planner, q_start, X_WT_target: RigidTransform, X_WR: RigidTransform | None = None,
              config: PlannerConfig | None = None, scene_query: SceneQuery | None = None, **kwargs) -> Plan:
    """Functional form of :meth:`ClipPlanner.plan_clip`.

    Args:
        plant_or_planner: a ClipPlanner (reused: fast), or a finalized Panda + tool MultibodyPlant
            (a planner is built for this call; then X_WR is required).
        q_start: (7,) current joint positions (rad); the shaft must already pass through the trocar.
        X_WT_target: desired clip pose of T in W.
        X_WR: trocar frame in W.
        config: PlannerConfig.
        scene_query: optional q -> min distance (m) of the shaft from the scene.
    """
    planner = _as_planner(plant_or_planner, X_WR, config)
    if isinstance(planner, Plan):
        return planner
    return planner.plan_clip(q_start, X_WT_target, scene_query, **kwargs)


def plan_retract(plant_or_planner, q_start, X_WR: RigidTransform | None = None,
                 config: PlannerConfig | None = None, scene_query: SceneQuery | None = None, **kwargs) -> Plan:
    """Functional form of :meth:`ClipPlanner.plan_retract`."""
    planner = _as_planner(plant_or_planner, X_WR, config)
    if isinstance(planner, Plan):
        return planner
    return planner.plan_retract(q_start, scene_query, **kwargs)


def _as_planner(plant_or_planner, X_WR, config):
    if isinstance(plant_or_planner, ClipPlanner):
        return plant_or_planner
    if X_WR is None:
        return failed_plan("X_WR (trocar pose) is required when a plant is given")
    return ClipPlanner(plant_or_planner, X_WR, config)


def spin_target(X_WT: RigidTransform, angle: float) -> RigidTransform:
    """X_WT rotated by ``angle`` about its own z axis (the shaft)."""
    R = X_WT.rotation().matrix() @ rot_z(angle)
    return RigidTransform(RotationMatrix(R), X_WT.translation())
