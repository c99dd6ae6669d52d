"""The planner's search (used by ClipPlanner, planner.py): candidate ptsd paths, the joint-path search over
each (search.py), the unreachability certificate and the IK cache.

A candidate is a spin (the exact one, its jaw-symmetric twin, their 2 pi windings; then, only where no
exact one has a path, spins off by up to ``spin_tolerance_rad``) and an order of motions. Its phases are
straight ptsd lines; the search runs over their coarse layers plus the retraction's (so the clip pose it
ends in is one the tool can back out of), the chosen chain is refined onto the fine samples, and each
phase is time-scaled and the whole plan verified as every plan is (plan_checks.py).

The certificate: after the first search of each jaw orientation failed, a batched Newton from fixed seeds,
the IK solutions cached from earlier targets and where those searches got to looks for any joint
configuration within the joint box that puts the jaws at the target through the trocar, at the spins
within the tolerance. None at all: the target is refused at once, with that reason, instead of after every
fallback. (The cache makes a planner's answers depend on what it planned before: the same sequence of
requests gives the same plans; a warmer cache can only find more.)
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.systems.rcm.fastkin import solve_poses
from lapclip.systems.rcm.paths import sample_ptsd_line
from lapclip.systems.rcm.plan_checks import failed_plan
from lapclip.systems.rcm.search import densify

ORDERS = ("paper", "spin_in_approach", "spin_first")


def candidate_phases(ptsd0: np.ndarray, ptsd_t: np.ndarray, standoff_m: float, order: str):
    """[(name, a, b)] ptsd lines of a clip motion from ptsd0 to ptsd_t in one order of motions: "paper":
    pan/tilt and depth to the waypoint ``standoff_m`` short of the target (approach), the spin there
    (align), the insertion; "spin_in_approach": the spin spread over the approach; "spin_first": the spin
    where the tool is, then the approach and the insertion."""
    ptsd_w = ptsd_t.copy()
    ptsd_w[3] -= standoff_m
    if order == "spin_first":
        ptsd_s = ptsd0.copy()
        ptsd_s[2] = ptsd_w[2]
        return [("align", ptsd0, ptsd_s), ("approach", ptsd_s, ptsd_w), ("insert", ptsd_w, ptsd_t)]
    ptsd_a = ptsd_w.copy()
    if order == "paper":
        ptsd_a[2] = ptsd0[2]
    return [("approach", ptsd0, ptsd_a), ("align", ptsd_a, ptsd_w), ("insert", ptsd_w, ptsd_t)]


class IkCache:
    """The certificate's answers and joint solutions of clip poses, kept across the plans of a procedure
    (the arm starts each clip near the last, and an operator re-plans the same target): keyed by the pose
    rounded to 1e-6 and the spins asked; the newest ``size`` entries, each (per-spin bool, solutions
    (n, 7))."""

    def __init__(self, size: int = 64):
        self.size = int(size)
        self._d: OrderedDict = OrderedDict()
        self.hits = 0

    @staticmethod
    def key(R: np.ndarray, p: np.ndarray) -> bytes:
        return np.concatenate((np.asarray(R, float).ravel(), np.asarray(p, float))).round(6).tobytes()

    def get(self, key: bytes):
        found = self._d.get(key)
        if found is not None:
            self.hits += 1
            self._d.move_to_end(key)
        return found

    def put(self, key: bytes, value) -> None:
        self._d[key] = value
        self._d.move_to_end(key)
        while len(self._d) > self.size:
            self._d.popitem(last=False)

    def seeds(self, limit: int = 16) -> np.ndarray:
        """Up to ``limit`` cached solutions, newest first, (n, 7)."""
        rows = [found for _, found in reversed(self._d.values()) if len(found)]
        return np.concatenate(rows)[:limit] if rows else np.zeros((0, 7))


class SearchPlanning:
    """Search-based planning on top of ClipPlanner's kinematics, limits and config (a mixin)."""

    def _poses(self, X: np.ndarray):
        """(R_WT (n, 3, 3), p_WT (n, 3)) of ptsd rows X (n, 4): R_RT = Rx(t) Ry(p) Rz(s), p_RT = d R_RT e_z."""
        X = np.atleast_2d(X)
        cp, sp = np.cos(X[:, 0]), np.sin(X[:, 0])
        ct, st = np.cos(X[:, 1]), np.sin(X[:, 1])
        cs, ss = np.cos(X[:, 2]), np.sin(X[:, 2])
        n = len(X)
        Rx = np.zeros((n, 3, 3))
        Rx[:, 0, 0] = 1.0
        Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = ct, -st, st, ct
        Ry = np.zeros((n, 3, 3))
        Ry[:, 1, 1] = 1.0
        Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 2, 0], Ry[:, 2, 2] = cp, sp, -sp, cp
        Rz = np.zeros((n, 3, 3))
        Rz[:, 2, 2] = 1.0
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = cs, -ss, ss, cs
        R_RT = Rx @ Ry @ Rz
        R_WT = self.R_WR @ R_RT
        return R_WT, self.p_WR + X[:, 3:4] * R_WT[:, :, 2]

    def _n_coarse(self, a, b) -> int:
        c = self.config
        return max(1, int(math.ceil(max(_travel(a, b) / c.search_step_m, _rotation(a, b) / c.search_step_rad))))

    def search_path(self, q0, phases, *, retract_to: float | None = None, spread: int | None = None):
        """Joint path along the phases [(name, a, b)] from q0 (7,), by the lane search; with ``retract_to``
        (a depth, m) the search prefers clip poses from which the tool can also back out along the shaft to
        that depth. Returns ([(name, a, b, qs (N, 7), samples (N, 4), their line parameter (N,))], '') or
        (None, reason)."""
        self.last_reached, self.last_retraction_path = None, False
        phases = [(n, a, b) for n, a, b in phases if np.max(np.abs(b - a)) >= 1e-9]
        if not phases:
            return None, "already at the target: nothing to plan"
        lines = [(a, b) for _, a, b in phases]
        if retract_to is not None and retract_to < phases[-1][2][3] - 1e-9:
            back = phases[-1][2].copy()
            back[3] = retract_to
            lines.append((phases[-1][2], back))
        A = np.array([a for a, _ in lines])
        D = np.array([b - a for a, b in lines])
        P = len(phases)
        u = np.concatenate([[0.0]] + [k + np.linspace(0.0, 1.0, self._n_coarse(a, b) + 1)[1:]
                                      for k, (a, b) in enumerate(lines)])

        def pose_at(uu):
            k = np.clip(np.floor(uu).astype(int), 0, len(lines) - 1)
            return self._poses(A[k] + (uu - k)[:, None] * D[k])

        min_du = 0.5 / max(len(sample_ptsd_line(a, b, self.config)) for a, b in lines)
        res = self.lanes.search(q0, u, pose_at, float(P), min_du, spread)
        self.search_seeds = np.vstack((self.search_seeds, self.lanes.last_nodes))[-32:]
        k = min(int(math.floor(res.reached)), len(lines) - 1)
        self.last_reached = A[k] + (res.reached - k) * D[k]      # the furthest ptsd any lane reached
        if res.Q is None:
            return None, f"unreachable: {res.reason} ({self._where(res.reached, phases)})"
        c = self.config
        # The fine samples of each phase (and of the retraction, where the chain goes through it), all in
        # one batched solve; then more of them where a joint moves more than path_step_joint_rad between
        # two (the time scaling's spline then stays on the RCM path between samples). Where the joint
        # path between two layers is not continuous, that step of the chain is barred and the chain
        # chosen again.
        n_lines = P + (1 if len(lines) > P and res.reached >= len(lines) - 1e-9 else 0)
        base = [np.linspace(0.0, 1.0, len(sample_ptsd_line(a, b, c))) for a, b in lines[:n_lines]]
        banned: dict = {}
        for _ in range(4):
            sfs = list(base)
            for last in (False, True):
                uf = np.concatenate([k + sf for k, sf in enumerate(sfs)])
                breaks = np.concatenate([np.arange(len(sf)) == 0 for sf in sfs])
                R_f, p_f = pose_at(uf)
                Q, bad = densify(self.bkin, res.Q, res.u, uf, R_f, p_f, self.lanes.j, self.lanes.q_min,
                                 self.lanes.q_max, c.max_joint_step_rad, breaks)
                if Q is None:
                    break
                steps = np.max(np.abs(np.diff(Q, axis=0)), axis=1)
                steps[breaks[1:]] = 0.0
                pieces = np.ceil(steps / c.path_step_joint_rad).astype(int)
                if last or pieces.max() <= 1:
                    break
                starts = np.concatenate(([0], np.cumsum([len(sf) for sf in sfs])))
                sfs = [np.concatenate([np.linspace(sf[t], sf[t + 1], pieces[starts[k] + t] + 1)[:-1]
                                       for t in range(len(sf) - 1)] + [sf[-1:]]) for k, sf in enumerate(sfs)]
            if Q is not None:
                break
            if uf[bad] > P - 1e-9 and n_lines > P:     # only the retraction's continuation: left out
                n_lines, base = P, base[:P]
                continue
            layer = int(np.clip(np.searchsorted(res.u, uf[bad], side="left"), 1, len(res.u) - 1))
            banned.setdefault(layer, []).append((res.idx[layer - 1], res.idx[layer]))
            u_keep, reached = res.u, res.reached
            res = self.lanes.rechain(res.state, banned)
            res.u, res.reached = u_keep, reached
            if res.Q is None:
                return None, f"unreachable: {res.reason} (the joint path is not continuous)"
        else:
            return None, "unreachable: the joint path between the layers is not continuous"
        out, start = [], 0
        for k, sf in enumerate(sfs):
            seg = Q[start:start + len(sf)]
            start += len(sf)
            if k < P:
                name, a, b = phases[k]
                out.append((name, a, b, seg, a[None, :] + sf[:, None] * (b - a)[None, :], sf))
        out[0][3][0] = q0
        self.last_retraction_path = n_lines > P
        return out, ""

    @staticmethod
    def _where(reached, phases) -> str:
        k = min(int(math.floor(reached)), len(phases) - 1)
        name, a, b = phases[k]
        x = a + (reached - k) * (b - a)
        return f"in the {name} phase at depth {x[3] * 1e3:.1f} mm, spin {math.degrees(x[2]):.0f} deg"

    def _search_plan(self, q0, phases, p_tissue, X_reached, scene_query, vessel, index, plan_id, *,
                     insert_end: bool, retract_to: float | None):
        """A plan along the phases by the search, time-scaled and verified; a failed Plan says why."""
        c = self.config
        path = None
        if self.config.search_single_lane_first:    # q0's lane alone first: most paths need no more
            path, why = self.search_path(q0, phases, retract_to=retract_to, spread=0)
            if path is not None and retract_to is not None and not self.last_retraction_path:
                path = None
        if path is None:
            path, why = self.search_path(q0, phases, retract_to=retract_to)
        if path is None:
            return failed_plan(why, X_reached, vessel, index, plan_id)
        t_all, q_all, qd_all, qdd_all, ph_all = [], [], [], [], []
        t_offset, t_insert_end = 0.0, float("nan")
        for name, a, b, qs, samples, sf in path:
            p_path = self._poses(samples)[1]
            traj = self._time_scale(qs, p_path, a, b, p_tissue, sf)
            if traj is None:
                return failed_plan(f"no time scaling found for the {name} phase", X_reached, vessel,
                                   index, plan_id)
            dur = float(traj.duration)
            ts = np.linspace(0.0, dur, max(2, int(math.ceil(dur / c.sample_dt)) + 1))
            first = 0 if not t_all else 1
            t_all.append(ts[first:] + t_offset)
            q_all.append(traj(ts)[first:])
            qd_all.append(traj(ts, 1)[first:])
            qdd_all.append(traj(ts, 2)[first:])
            ph_all.append(np.full(len(ts) - first, name, dtype=object))
            t_offset += dur
            if name == "insert":
                t_insert_end = t_offset
        Q = np.concatenate(q_all)
        Q[0] = q0
        Q[-1] = path[-1][3][-1]
        plan = self._verify(np.concatenate(t_all), Q, np.concatenate(qd_all), np.concatenate(qdd_all),
                            np.concatenate(ph_all), X_reached, p_tissue, scene_query, vessel, index, plan_id,
                            t_insert_end if insert_end else t_offset)
        plan.verification["planner"] = "search"
        plan.verification["retraction_path"] = bool(retract_to is not None and self.last_retraction_path)
        return plan

    def clip_candidate(self, q0, ptsd0, ptsd_t, scene_query, vessel, index, X_WT_target, order):
        """The search's plan for one spin (ptsd_t[2]) and one order of motions."""
        c = self.config
        phases = candidate_phases(ptsd0, ptsd_t, c.standoff_m, order)
        for name, x in (("target", ptsd_t), ("waypoint", phases[-1][1])):
            why = self.ptsd_limits.violation(x)
            if why:
                return failed_plan(f"{name} beyond the ptsd limits: {why}", X_WT_target, vessel, index)
        R_reached, p_reached = self.pose_of(ptsd_t)
        X_reached = RigidTransform(RotationMatrix(R_reached), p_reached)
        plan_id = self._plan_id("clip", vessel, index, q0, ptsd_t)
        plan = self._search_plan(q0, phases, p_reached, X_reached, scene_query, vessel, index, plan_id,
                                 insert_end=True, retract_to=min(c.retract_depth_m, float(ptsd_t[3])))
        plan.verification["order"] = order
        return plan

    def certificate(self, ptsd_t: np.ndarray, spins, q0, quick: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(per spin: some joint configuration within the joint box reaches the target at that spin (bool
        array), the solutions found (n, 7)). One batched Newton from seeds (q0, the cached solutions of
        earlier targets and, unless ``quick``, the joint-range middle, fixed spread configurations and where
        this plan's searches got to),
        the lane joint held at values over its range; spins 2 pi apart are the same pose."""
        wrapped = np.round(np.mod(np.asarray(spins, float) + np.pi, 2 * np.pi) - np.pi, 9)
        uniq, inverse = np.unique(wrapped, return_inverse=True)
        X = np.repeat(np.asarray(ptsd_t, float)[None, :], len(uniq), axis=0)
        X[:, 2] = uniq
        R_u, p_u = self._poses(X)
        key = IkCache.key(R_u[0], p_u[0]) + uniq.tobytes() + bytes([quick])
        hit = self.ik_cache.get(key)
        if hit is not None:
            per, found = hit
            return per[inverse], found
        lo, hi = self.lanes.q_min, self.lanes.q_max
        j = self.lanes.j
        if quick:                       # q0 and the newest cached solutions, at 5 values of the lane joint
            base = np.vstack((np.asarray(q0, float)[None, :], self.ik_cache.seeds(4)))
            values = np.linspace(lo[j], hi[j], 5)
        else:
            base = np.vstack((np.asarray(q0, float)[None, :], self._cert_seeds, self.ik_cache.seeds(8),
                              self.search_seeds[::max(1, len(self.search_seeds) // 8)]))
            values = np.linspace(lo[j], hi[j], 7)
        seeds = np.repeat(base, len(values), axis=0)
        seeds[:, j] = np.tile(values, len(base))
        n = len(seeds)
        R_d = np.repeat(R_u, n, axis=0)
        p_d = np.repeat(p_u, n, axis=0)
        S = np.tile(seeds, (len(uniq), 1))
        Q, ok, _, _ = solve_poses(self.bkin, S, R_d, p_d, j, S[:, j], iterations=15 if quick else 20, tol_m=1e-6,
                                  tol_rad=1e-5, give_up_after=10, give_up_error=0.2, damping=1e-3, give_up_stalled=True,
                                  groups=None if quick else np.repeat(np.arange(len(uniq)), n))
        ok &= np.all((Q >= lo) & (Q <= hi), axis=1)
        per = ok.reshape(len(uniq), n).any(axis=1)
        found = Q[ok]
        self.ik_cache.put(key, (per, found))
        return per[inverse], found


def _travel(a, b) -> float:
    d = max(a[3], b[3])
    return max(abs(b[3] - a[3]), d * abs(b[0] - a[0]), d * abs(b[1] - a[1]))


def _rotation(a, b) -> float:
    return max(abs(b[0] - a[0]), abs(b[1] - a[1]), abs(b[2] - a[2]))


def cert_seeds(q_min, q_max, n: int = 6) -> np.ndarray:
    """Fixed spread seeds for the certificate: the joint-range middle and n configurations of a fixed
    generator within the middle 80 % of each range (the same on every run)."""
    q_min, q_max = np.asarray(q_min, float), np.asarray(q_max, float)
    mid = 0.5 * (q_min + q_max)
    rng = np.random.default_rng(31)
    return np.vstack((mid, mid + 0.4 * (q_max - q_min) * rng.uniform(-1.0, 1.0, (n, 7))))
