"""The planner's diff-IK tracking (used by ClipPlanner, planner.py, where the search finds no path).

Each phase's ptsd samples are followed by iterating the controller's RCM QP from the previous joint
solution (the redundancy centred on a nominal posture); where that runs into a joint limit, the
redundancy is steered towards each other joint solution of the phase's end pose. Slower than the search
(searchplan.py) and local, so it is the last resort, after the search and the certificate.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.systems.rcm.kinematics import rotation_error
from lapclip.systems.rcm.paths import sample_ptsd_line
from lapclip.systems.rcm.plan_checks import failed_plan
from lapclip.systems.types import Plan


class DiffIkTracking:
    """Diff-IK tracking of ptsd phases on top of ClipPlanner's kinematics, QP and config (a mixin)."""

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
            traj = self._time_scale(qs, p_path, a, b, p_tissue)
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
