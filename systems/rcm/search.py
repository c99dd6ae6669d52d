"""Joint-path search along a ptsd path in the RCM-constrained configuration space (the planner: planner.py).

Along a ptsd path every pose passes the shaft through the trocar; what is left to choose is the arm's
redundant degree of freedom (docs/reference/rcm-math.md). It is parameterized by one joint (``lane_joint``,
held at values on a grid of spacing ``lane_step_rad``): a *lane* is the continuous family of joint
solutions with that joint at one grid value. The search walks the path's coarse layers (poses about
2 cm / 0.2 rad apart), continuing every lane from the previous layer by a batched Newton step
(:func:`~lapclip.systems.rcm.fastkin.solve_poses`), opening the neighbouring lanes from each live one, and
then picks by dynamic programming the cheapest chain of live nodes from the start configuration to the
last layer (joint motion, a lane change counts extra, closeness to the joint limits is penalized), with
no step between layers larger than ``max_step_rad``. The chosen chain is then refined onto the fine ptsd
samples (:func:`densify`), one batched Newton solve for all of them.

A search either returns a joint path or says where the lanes ran out (the last layer any lane reached):
it never returns a path with a jump, and every returned configuration is within the given joint box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lapclip.systems.rcm.fastkin import BatchKinematics, solve_poses


@dataclass
class LaneResult:
    """Q: (L, 7) joint path over the layers (None when no chain exists); lanes: (L,) lane value of the
    held joint per layer; u: (L,) the layers' path coordinates; reached: the furthest path coordinate a
    live lane reached; reason: '' or why not."""

    Q: np.ndarray | None
    lanes: np.ndarray | None
    u: np.ndarray | None
    reached: float
    reason: str
    state: tuple | None = None
    idx: np.ndarray | None = None


class LaneSearch:
    """Lane continuation + dynamic programming over the coarse layers of a ptsd path.

    Args:
        kin: BatchKinematics of the arm.
        q_min, q_max: (7,) joint box every configuration must stay in (rad; the planner's margins applied).
        lane_joint: index of the joint that parameterizes the redundancy.
        lane_step_rad: spacing of the lane grid.
        max_step_rad: largest change of any joint between consecutive layers.
        switch_cost, limit_cost, limit_band_rad: DP costs (rad^2 units): per lane change, and per
            joint closer than ``limit_band_rad`` to a limit (quadratic in the shortfall).
    """

    def __init__(self, kin: BatchKinematics, q_min, q_max, *, lane_joint: int = 6, lane_step_rad: float = 0.1,
                 max_step_rad: float = 0.6, switch_cost: float = 0.002, limit_cost: float = 1.0,
                 limit_band_rad: float = 0.2, spread: int = 1):
        self.kin = kin
        self.q_min = np.asarray(q_min, float)
        self.q_max = np.asarray(q_max, float)
        self.j = int(lane_joint)
        self.step = float(lane_step_rad)
        self.max_step = float(max_step_rad)
        self.switch_cost = float(switch_cost)
        self.limit_cost = float(limit_cost)
        self.band = float(limit_band_rad)
        self.spread = max(1, int(spread))
        self.last_nodes = np.zeros((0, 7))

    def _grid(self, q0: np.ndarray) -> tuple[np.ndarray, int]:
        v0 = float(q0[self.j])
        lo = int(np.floor((self.q_min[self.j] - v0) / self.step + 1e-9))
        hi = int(np.floor((self.q_max[self.j] - v0) / self.step + 1e-9))
        ks = np.arange(lo, hi + 1)
        values = v0 + ks * self.step
        keep = (values >= self.q_min[self.j]) & (values <= self.q_max[self.j])
        ks = ks[keep]
        return v0 + ks * self.step, int(np.flatnonzero(ks == 0)[0])

    def _inside(self, Q: np.ndarray) -> np.ndarray:
        return np.all((Q >= self.q_min) & (Q <= self.q_max), axis=1)

    def search(self, q0: np.ndarray, u: np.ndarray, pose_at, u_required: float, min_du: float,
               spread: int | None = None) -> LaneResult:
        """Joint path from q0 (7,) along a path given by its layer coordinates u (L,) (increasing; u[0] is
        q0's own pose) and ``pose_at(u) -> (R (n, 3, 3), p (n, 3))``. Where no lane continues to the next
        layer, a layer half way is put in first (down to ``min_du``). The chain must reach u_required;
        beyond it (a retraction that is only preferred) it goes as far as any lane does. ``spread``
        (default the constructor's) 0: q0's lane alone (no lane changes; the quick first try)."""
        sp = self.spread if spread is None else max(0, int(spread))
        q0 = np.asarray(q0, float)
        values, m0 = self._grid(q0)
        M = len(values)
        us = [float(x) for x in u]
        R_d, p_d = pose_at(np.asarray(us))
        poses = [(R_d[k], p_d[k]) for k in range(len(us))]
        Q = [np.zeros((M, 7))]
        alive = [np.zeros(M, bool)]
        Q[0][m0] = q0
        alive[0][m0] = True
        _, _, _, _, T0 = solve_poses(self.kin, q0[None], R_d[:1], p_d[:1], self.j, q0[self.j:self.j + 1],
                                     iterations=0, tol_m=np.inf, tol_rad=np.inf, tangents=True)
        tang = [np.zeros((M, 7))]
        tang[0][m0] = T0[0]
        u_done = [us[0]]
        i = 1
        while i < len(us):
            prev, Qp = alive[-1], Q[-1]
            live = np.flatnonzero(prev)
            # Candidates: every lane within ``spread`` of a live one; seed: the nearest live lane's node
            # (its own where it lives), extrapolated along the path where that lane has the layer before.
            ms = np.arange(max(0, live[0] - sp), min(M, live[-1] + sp + 1))
            near = live[np.abs(ms[:, None] - live[None, :]).argmin(axis=1)]
            keep = np.abs(near - ms) <= sp
            ms, src = ms[keep], near[keep]
            # Along the self-motion to the lane's value (the tangent there), then along the path as the
            # source lane moved over the layer before.
            seed = Qp[src] + (values[ms] - values[src])[:, None] * tang[-1][src]
            if len(Q) >= 2:
                both = alive[-2][src]
                f = (us[i] - u_done[-1]) / max(u_done[-1] - u_done[-2], 1e-12)
                seed[both] += min(f, 2.0) * (Qp[src[both]] - Q[-2][src[both]])
            seed[:, self.j] = values[ms]
            n = len(ms)
            R_i, p_i = poses[i]
            Qn, ok, _, _, Tn = solve_poses(self.kin, seed, np.broadcast_to(R_i, (n, 3, 3)),
                                           np.broadcast_to(p_i, (n, 3)), self.j, values[ms],
                                           iterations=6, tol_m=1e-4, tol_rad=1e-3, tangents=True, step_tol=1e-5)
            ok &= self._inside(Qn)
            ok &= np.max(np.abs(Qn - Qp[src]), axis=1) <= self.max_step
            if not ok.any():
                du = us[i] - u_done[-1]
                if du > 2 * min_du:              # a layer half way, then this one again
                    u_mid = u_done[-1] + 0.5 * du
                    R_m, p_m = pose_at(np.array([u_mid]))
                    us.insert(i, u_mid)
                    poses.insert(i, (R_m[0], p_m[0]))
                    continue
                break
            Qi = np.zeros((M, 7))
            Qi[ms[ok]] = Qn[ok]
            ai = np.zeros(M, bool)
            ai[ms[ok]] = True
            Ti = np.zeros((M, 7))
            Ti[ms[ok]] = Tn[ok]
            Q.append(Qi)
            alive.append(ai)
            tang.append(Ti)
            u_done.append(us[i])
            i += 1
        reached = len(u_done) - 1
        self.last_nodes = Q[-1][alive[-1]].copy()      # where the lanes got to (seeds for the certificate)
        if u_done[-1] < u_required - 1e-9:
            return LaneResult(None, None, None, u_done[-1], "no joint solution continues along the path")
        state = (np.array(Q), np.array(alive), values, m0, sp)
        res = self.rechain(state, {})
        res.u = np.array(u_done)
        res.reached = float(u_done[reached])
        return res

    def rechain(self, state, banned: dict) -> LaneResult:
        """The chain over a search's nodes (``LaneResult.state``) without the ``banned`` steps
        ({layer: [(from lane, to lane)]}): where the joint path between two layers turned out not to be
        continuous (:func:`densify`), that step is barred and the chain chosen again."""
        res, idx = self._chain(*state, banned=banned)
        res.state, res.idx = state, idx
        return res

    def _chain(self, Q, alive, values, m0, spread, banned=None):
        """(LaneResult, lane index per layer): the cheapest chain from q0's node to the last layer, without
        the ``banned`` steps ({layer: [(from lane, to lane)]})."""
        L, M = alive.shape
        margin = np.minimum(Q - self.q_min, self.q_max - Q)                     # (L, M, 7)
        node = self.limit_cost * np.sum(np.maximum(0.0, self.band - margin) ** 2, axis=2)
        node[~alive] = np.inf
        D = np.arange(-spread, spread + 1)
        src = np.arange(M)[None, :] - D[:, None]                                # (nD, M): edge src -> m
        valid = (src >= 0) & (src < M)
        src = np.clip(src, 0, M - 1)
        switch = self.switch_cost * np.abs(D)[:, None]
        cost = np.full(M, np.inf)
        cost[m0] = 0.0
        back = np.zeros((L, M), int)
        for i in range(1, L):
            step = Q[i][None, :, :] - Q[i - 1][src]                              # (nD, M, 7)
            c = cost[src] + np.einsum("dmj,dmj->dm", step, step) + switch + node[i][None, :]
            c[~valid | (np.max(np.abs(step), axis=2) > self.max_step)] = np.inf
            for a, b in (banned or {}).get(i, ()):
                c[(src[:, b] == a), b] = np.inf
            k = np.argmin(c, axis=0)
            cost = c[k, np.arange(M)]
            back[i] = src[k, np.arange(M)]
        if not np.isfinite(cost).any():
            return LaneResult(None, None, None, 0.0, "no continuous joint path over the layers"), None
        m = int(np.argmin(cost))
        idx = np.zeros(L, int)
        for i in range(L - 1, -1, -1):
            idx[i] = m
            m = back[i, m]
        return LaneResult(Q[np.arange(L), idx].copy(), values[idx].copy(), None, 0.0, ""), idx


def densify(kin: BatchKinematics, Q_layers: np.ndarray, u_layers: np.ndarray, u: np.ndarray, R_d: np.ndarray,
            p_d: np.ndarray, joint: int, q_min, q_max, max_step_rad: float, breaks=None):
    """Joint solutions at the fine samples between the chain's layers.

    Args:
        Q_layers: (L, 7) the chain's layer configurations at path coordinates u_layers (L,).
        u: (K,) the fine samples' path coordinates (within u_layers' range, increasing within each piece).
        R_d, p_d: (K, 3, 3), (K, 3) the fine samples' tip poses.
        breaks: (K,) bool, True where a sample starts a new piece (no step is checked into it).
    Returns:
        (Q (K, 7), -1) or (None, the first sample that did not converge, left the joint box or jumped by
        more than ``max_step_rad``): Newton from the configuration interpolated between the layers (the
        held joint interpolated too) to each sample's pose, to 1e-6 m and 1e-5 rad.
    """
    u = np.asarray(u, float)
    i1 = np.clip(np.searchsorted(u_layers, u, side="left"), 1, len(u_layers) - 1)
    i0 = i1 - 1
    f = ((u - u_layers[i0]) / np.maximum(u_layers[i1] - u_layers[i0], 1e-12))[:, None]
    seed = (1 - f) * Q_layers[i0] + f * Q_layers[i1]
    Q, ok, _, _ = solve_poses(kin, seed, R_d, p_d, joint, seed[:, joint], iterations=10, tol_m=1e-6,
                              tol_rad=1e-5, step_tol=1e-6)
    ok &= np.all((Q >= q_min) & (Q <= q_max), axis=1)
    if len(Q) > 1:
        jump = np.max(np.abs(np.diff(Q, axis=0)), axis=1) > max_step_rad
        if breaks is not None:
            jump &= ~np.asarray(breaks, bool)[1:]
        ok[1:] &= ~jump
    if not ok.all():
        return None, int(np.flatnonzero(~ok)[0])
    return Q, -1


