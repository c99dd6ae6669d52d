"""Clip motion planning through the trocar: ptsd path -> joint path (search) -> time scaling -> verification.

A clip motion has three phases (seed paper): approach (pan/tilt onto the target's line through the
trocar, depth to the waypoint ``standoff_m`` = 2.3 cm short of the target), align (spin about the shaft
at the waypoint, so the jaws straddle the vessel before insertion), insert (along the shaft to the
target). Each phase is a straight line in ptsd space, so every intermediate pose respects the RCM; the
joint path along it is found by the lane search over the arm's redundancy (searchplan.py, search.py;
the controller's QP iterated along the path, tracking.py, is the last resort), time-parameterized (start
and end at rest, joint velocity/acceleration limits with a margin, a tip speed limit that is lower near
tissue; paths.py), and then verified by sampling against the true limits, the RCM tolerance and the scene
clearance. A plan that fails has ``ok=False`` and the reason; the controller refuses it. The order of the
candidates (spins, orders of motions, the certificate, the spin tolerance): ``_plan_clip``.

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
from lapclip.systems.rcm.fastkin import BatchKinematics
from lapclip.systems.rcm.kinematics import RcmKinematics
from lapclip.systems.rcm.paths import joint_limit_constraints, time_scale_phase
from lapclip.systems.rcm.plan_checks import SceneQuery, failed_plan, ptsd_limits_from_config, verify_plan
from lapclip.systems.rcm.ptsd import pose_to_ptsd, ptsd_to_pose, wrap_angle
from lapclip.systems.rcm.qp import RcmQp
from lapclip.systems.rcm.search import LaneSearch
from lapclip.systems.rcm.searchplan import ORDERS, IkCache, SearchPlanning, cert_seeds
from lapclip.systems.rcm.tracking import DiffIkTracking
from lapclip.systems.types import Plan

log = logging.getLogger(__name__)


class ClipPlanner(SearchPlanning, DiffIkTracking):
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
        # The search (searchplan.py): batched kinematics, the lanes inside the IK's joint box, the IK cache.
        c = self.config
        self.bkin = BatchKinematics(plant, X_WR.translation())
        self.lanes = LaneSearch(self.bkin, self.ik_qp.q_min, self.ik_qp.q_max, lane_joint=c.search_lane_joint,
                                lane_step_rad=c.search_lane_step_rad, max_step_rad=c.search_max_step_rad,
                                spread=c.search_lane_spread)
        self.ik_cache = IkCache()
        self.last_reached, self.last_retraction_path = None, False
        self._cert_seeds = cert_seeds(limits.q_min, limits.q_max)
        self.search_seeds = np.zeros((0, 7))     # where this plan's searches got to (certificate seeds)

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
        # The jaws are symmetric: the pose turned by pi about T_z places the same clip; spins that differ
        # by 2 pi are the same pose reached by another winding of the wrist. In order (searchplan.py):
        # 1. each exact spin by the search, those the quick certificate finds joint solutions for first,
        #    nearest first, in each order of motions (an order after the paper's only where the paper's
        #    did not stop in the spin itself: there the spin's range at that pose ends, for every order);
        # 2. after the paper's order at the nearest spin of each jaw orientation, the certificate: no joint
        #    solution at the target at any spin within the tolerance means a refusal now;
        # 3. the spin nearest the exact one that has a path, within spin_tolerance_rad: the tolerance's
        #    end first (towards where the search got to), then bisected twice;
        # 4. the diff-IK tracking (tracking.py) over the same candidates.
        # The first verified plan wins; otherwise the first motion that only the scene's clearance refused
        # is reported (where the shaft would meet what was seen), else the first failure.
        bases = [ptsd_t[2]] + ([wrap_angle(ptsd_t[2] + np.pi, ptsd0[2])] if jaw_symmetric else [])
        spins = sorted({round(b + k * 2 * np.pi, 12) for b in bases for k in (-1, 0, 1)},
                       key=lambda a: abs(a - ptsd0[2]))
        spins = [a for a in spins if abs(a - ptsd0[2]) <= 1.5 * np.pi] or spins[:1]
        tol = max(0.0, float(c.spin_tolerance_rad))
        failures: list[Plan] = []

        def attempt(spin, off, order, search=True):
            ptsd_s = ptsd_t.copy()
            ptsd_s[2] = spin + off
            if search:
                plan = self.clip_candidate(q0, ptsd0, ptsd_s, scene_query, vessel, index, X_WT_target, order)
            else:
                plan = self._plan_with_spin(q0, ptsd0, ptsd_s, scene_query, vessel, index, X_WT_target,
                                            order=order)
            plan.verification["spin_offset_rad"] = float(off)
            if plan.ok:
                # The tool must also be able to back out from where this plan ends: a clip plan whose
                # retraction is infeasible would leave the jaws at the vessel. The search's path already
                # continues along the shaft to the retraction depth (a joint path within the limits)
                # where ``retraction_path``; otherwise the retraction is planned and verified now.
                if plan.verification.get("retraction_path"):
                    return plan
                self._clip_plans = (self._clip_plans + [plan])[-8:]     # a retraction may go back its way
                back = self.plan_retract(plan.q[-1], scene_query, vessel=vessel, index=index)
                if back.ok:
                    return plan
                plan = failed_plan(f"no retraction from this clip pose: {back.reason}", X_WT_target, vessel,
                                   index, plan.plan_id)
            failures.append(plan)
            return None

        def accept(plan):
            if not any(p is plan for p in self._clip_plans):
                self._clip_plans = (self._clip_plans + [plan])[-8:]
            return plan

        self.search_seeds = np.zeros((0, 7))
        quick = dict(zip(spins, self.certificate(ptsd_t, spins, q0, quick=True)[0]))
        certified = None
        offs = (0.0, -tol, -0.5 * tol, 0.5 * tol, tol)

        def certify():
            # The certificate: any joint solution at all, at any spin within the tolerance?
            per, _ = self.certificate(ptsd_t, [s + o for s in spins for o in offs], q0)
            if not per.any():
                return None
            return dict(zip(spins, per.reshape(len(spins), len(offs))[:, 0]))

        def refusal(first):
            return failed_plan("unreachable: no joint configuration within the joint limits puts the jaws at the "
                               f"target through the trocar at any spin within {math.degrees(tol):.0f} deg"
                               + (f" (first refusal: {first})" if first else ""), X_WT_target, vessel, index)

        reached: dict[float, float] = {}                 # spin -> the spin the paper order's search got to
        # The paper's order at the nearest spin of each jaw orientation first (those the quick certificate
        # finds a solution for first), then the certificate (seeded also where those searches got to: no
        # solution at all is a refusal now), then the other spins and orders.
        order_s = sorted(spins, key=lambda s: not quick[s])
        firsts = [order_s[0]] + [s for s in order_s[1:] if abs(np.mod(s - order_s[0], 2 * np.pi) - np.pi) < 1e-6][:1]
        queue = [(s, ORDERS[0]) for s in firsts] + [None]
        queue += [(s, o) for s in order_s for o in ORDERS if (s, o) not in queue]
        stopped: set = set()
        while queue:
            item = queue.pop(0)
            if item is None:
                certified = certify()
                if certified is None:
                    return refusal(failures[0].reason if failures else "")
                continue
            spin, order = item
            if spin in stopped:
                continue
            done = attempt(spin, 0.0, order)
            if done is not None:
                return accept(done)
            got = self.last_reached
            if order == ORDERS[0] and got is not None:
                reached[spin] = float(got[2])
                # Stopped in the spin itself: that pose's range of spins ends there, for every order.
                if abs(got[2] - spin) > 1e-6 and abs(got[2] - ptsd0[2]) > 1e-6:
                    stopped.add(spin)
        if tol > 0.0:
            # Nearest first: the spins whose search got closest to them, then the others both ways.
            # (Where that is not known: towards the start's spin first, then away. A winding more than
            # half a turn away, last.)
            known = sorted((abs(g - s), float(np.sign(g - s)), s) for s, g in reached.items()
                           if 1e-6 < abs(g - s) <= tol)
            back = {s: float(np.sign(ptsd0[2] - s)) or 1.0 for s in spins}      # towards the start's spin
            tries = known + [(0.0, sg * back[s], s) for s in spins if all(s != k[2] for k in known)
                             for sg in (1.0, -1.0)]
            tries.sort(key=lambda x: abs(x[2] - ptsd0[2]) > np.pi)
            for gap, sign, spin in tries:
                lo = min(gap, tol)
                for order in ORDERS:
                    best = attempt(spin, sign * tol, order)
                    if best is None:
                        continue
                    hi = tol
                    for _ in range(2):
                        mid = 0.5 * (lo + hi)
                        plan = attempt(spin, sign * mid, order)
                        if plan is not None:
                            best, hi = plan, mid
                        else:
                            lo = mid
                    return accept(best)
        if c.diff_ik_fallback:
            for off in [0.0] + [o for d in (0.5 * tol, tol) for o in (-d, d) if d > 0]:
                for order in ORDERS:
                    for spin in spins:
                        done = attempt(spin, off, order, search=False)
                        if done is not None:
                            return accept(done)
        blocked = [f for f in failures if f.reason.startswith(("collision:", "clearance not verified:"))]
        return blocked[0] if blocked else failures[0]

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
            X_e = RigidTransform(RotationMatrix(R_e), p_e)
            phases = [("retract", ptsd0, ptsd_e)]
            plan = self._search_plan(q0, phases, p_tissue, X_e, scene_query, vessel, index, plan_id,
                                     insert_end=False, retract_to=None)
            if not plan.ok and c.diff_ik_fallback:
                plan = self._plan_phases(q0, phases, p_tissue, X_e, scene_query, vessel, index, plan_id,
                                         insert_end=False)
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

    def _time_scale(self, qs, p_path, a, b, p_tissue, s_line=None):
        """One phase's time scaling (paths.py): the planner's own TOPP, or toppra (``time_scaling``)."""
        c = self.config
        if c.time_scaling == "topp":
            return time_scale_phase(qs, p_path, a, b, p_tissue, c, [], limits=self.limits, s_line=s_line)
        if self._toppra_limits is None:     # built once: their constructors format long strings
            self._toppra_limits = joint_limit_constraints(self.limits, c)
        return time_scale_phase(qs, p_path, a, b, p_tissue, c, self._toppra_limits)

    def _plan_id(self, kind, vessel, index, q0, ptsd_end) -> str:
        """Unique per planning call (a counter), plus a hash of the inputs: re-planning the same motion
        gives a new id, so a controller that refused or finished the old one accepts it."""
        self._count += 1
        h = hashlib.sha1(np.concatenate((q0, ptsd_end)).round(7).tobytes()).hexdigest()[:8]
        return f"{kind}-{vessel or 'target'}-{index}-{self._count}-{h}"

    def _verify(self, t_s, Q, Qd, Qdd, phase, X_reached, p_tissue, scene_query, vessel, index, plan_id,
                t_end) -> Plan:
        return verify_plan(self.bkin, self.limits, self.config, t_s, Q, Qd, Qdd, phase, X_reached, p_tissue,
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
