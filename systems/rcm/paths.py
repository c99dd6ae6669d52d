"""The ptsd paths of a clip plan and their time scaling (docs/reference/rcm-math.md; the planner: planner.py).

Each phase of a plan is a straight line in ptsd space (pan, tilt, spin in rad, depth in m), so every
pose on it passes through the RCM. :func:`sample_ptsd_line` samples such a line; :func:`time_scale_phase`
time-parameterizes the phase's joint path (start and end at rest) under the joint velocity and
acceleration limits (with the planner's margins) and a tip speed limit that is lower near tissue: with
the planner's own TOPP (:func:`topp_phase`) or with toppra (:func:`joint_limit_constraints`).
"""

from __future__ import annotations

import math

import numpy as np

from lapclip.systems.rcm.config import PlannerConfig


def sample_ptsd_line(a: np.ndarray, b: np.ndarray, config: PlannerConfig) -> np.ndarray:
    """(N, 4) ptsd samples on the straight ptsd line from a to b (N >= 2), spaced at most
    ``config.path_step_m`` of tip travel and ``config.path_step_rad`` of rotation."""
    c = config
    d = max(a[3], b[3])
    travel = max(abs(b[3] - a[3]), d * abs(b[0] - a[0]), d * abs(b[1] - a[1]))
    rot = max(abs(b[0] - a[0]), abs(b[1] - a[1]), abs(b[2] - a[2]))
    n = max(1, int(math.ceil(max(travel / c.path_step_m, rot / c.path_step_rad))))
    s = np.linspace(0.0, 1.0, n + 1)
    return a[None, :] + s[:, None] * (b - a)[None, :]


_PATH_SPEED_CLASS = None


def _path_speed_constraint(sd_max_func, dof: int):
    """toppra constraint sdot <= sd_max(s) (a first-order bound, written as bounds on x = sdot^2)."""
    global _PATH_SPEED_CLASS
    if _PATH_SPEED_CLASS is None:
        from toppra.constraint import LinearConstraint

        class PathSpeedConstraint(LinearConstraint):
            def __init__(self, func, n_dof):
                super().__init__()
                self.dof = n_dof
                self._func = func
                self._format_string = "    Path speed limit\n"

            def compute_constraint_params(self, path, gridpoints):
                sd = np.array([self._func(s) for s in gridpoints])
                xbound = np.zeros((len(gridpoints), 2))
                xbound[:, 1] = sd ** 2
                return None, None, None, None, None, None, xbound

        _PATH_SPEED_CLASS = PathSpeedConstraint
    return _PATH_SPEED_CLASS(sd_max_func, dof)


def joint_limit_constraints(limits, config: PlannerConfig) -> list:
    """toppra joint velocity and acceleration constraints: the limits (rad/s, rad/s^2) times the
    planner's margins. Built once per planner (their constructors format long strings)."""
    import toppra.constraint as constraint

    vlim = np.vstack((-limits.v_max, limits.v_max)).T * config.velocity_margin
    alim = np.vstack((-limits.a_max, limits.a_max)).T * config.acceleration_margin
    return [constraint.JointVelocityConstraint(vlim), constraint.JointAccelerationConstraint(alim)]


def _path_speed_bounds(p_path, a, b, p_tissue, config: PlannerConfig, grid: np.ndarray,
                       s_line: np.ndarray | None = None) -> np.ndarray:
    """sdot bound (path parameter s in [0, 1] per second) at each grid point, from the tip speed limit
    (lower near tissue) and the angular speed limit of the ptsd rotations (constant rates along the ptsd
    line; ``s_line`` (N,): where each sample lies on the line, default evenly spaced). The sample
    interval k spans s in [k / n, (k + 1) / n]; a grid point takes the smallest bound of the intervals
    its neighbouring grid intervals reach into (the bound changes from one sample interval to the next)."""
    c = config
    n = len(p_path) - 1
    dp = np.linalg.norm(np.diff(p_path, axis=0), axis=1) * n                  # |dp/ds| per interval
    d_tissue = np.linalg.norm(p_path - p_tissue, axis=1)
    near = np.minimum(d_tissue[:-1], d_tissue[1:]) < c.near_tissue_m
    v = np.where(near, c.tip_speed_near_tissue, c.tip_speed_max)
    sb = np.where(dp > 1e-12, v / np.maximum(dp, 1e-12), np.inf)
    dang = max(abs(b[0] - a[0]), abs(b[1] - a[1]), abs(b[2] - a[2]))
    if dang > 1e-9:
        # Rotation per unit of s in each interval: dang * (line parameter change) * n.
        dline = np.full(n, 1.0 / n) if s_line is None else np.diff(np.asarray(s_line, float))
        sb = np.minimum(sb, c.tip_angular_speed_max / (dang * np.maximum(dline * n, 1e-12)))
    sb = np.minimum(sb, 1e3)
    dg = (grid[-1] - grid[0]) / max(len(grid) - 1, 1)
    lo = np.clip(np.floor((grid - dg) * n + 1e-9).astype(int), 0, n - 1)
    hi = np.clip(np.ceil((grid + dg) * n - 1e-9).astype(int) - 1, 0, n - 1)
    # min over sb[lo[k] .. hi[k]] (windows of at most w intervals), as a min of shifted copies
    w = int(np.max(hi - lo)) + 1
    out = np.full(len(grid), np.inf)
    for t in range(w):
        idx = np.minimum(lo + t, hi)
        out = np.minimum(out, sb[idx])
    return out


class PhaseTrajectory:
    """q(s(t)) of one phase: a cubic spline q(s) through the joint path and a path parameterization with
    constant sddot between grid points (at rest at both ends). ``traj(ts)``, ``traj(ts, 1)``,
    ``traj(ts, 2)``: joint positions, velocities, accelerations (K, 7) at times ts (s); ``duration`` s."""

    def __init__(self, spline, grid: np.ndarray, x: np.ndarray):
        self.spline = spline
        self.grid = grid
        self.x = x
        self.sd = np.sqrt(x)
        ds = np.diff(grid)
        self.u = np.diff(x) / (2.0 * ds)
        self.t = np.concatenate(([0.0], np.cumsum(2.0 * ds / np.maximum(self.sd[:-1] + self.sd[1:], 1e-12))))
        self.duration = float(self.t[-1])

    def __call__(self, ts, order: int = 0):
        ts = np.clip(np.asarray(ts, float), 0.0, self.duration)
        k = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, len(self.u) - 1)
        tau = ts - self.t[k]
        u = self.u[k]
        s = np.clip(self.grid[k] + self.sd[k] * tau + 0.5 * u * tau * tau, self.grid[k], self.grid[k + 1])
        if order == 0:
            return self.spline(s)
        sd = np.maximum(self.sd[k] + u * tau, 0.0)
        if order == 1:
            return self.spline(s, 1) * sd[:, None]
        return self.spline(s, 2) * (sd * sd)[:, None] + self.spline(s, 1) * u[:, None]


def topp_phase(qs: np.ndarray, p_path: np.ndarray, a: np.ndarray, b: np.ndarray, p_tissue: np.ndarray,
               config: PlannerConfig, limits, s_line: np.ndarray | None = None) -> PhaseTrajectory | None:
    """Time-optimal path parameterization of one phase (the reachability analysis of TOPP-RA, Pham and
    Pham 2018, on ``config.toppra_gridpoints`` points, or one per sample where there are more), at rest
    at both ends.

    The state is x = sdot^2 at each grid point and the control u = sddot, constant over each interval;
    the joint accelerations q' u + q'' x are bounded at both ends of every interval, the joint velocities
    |q'| sdot and the path speed at every grid point (limits times the planner's margins). A backward
    pass gives the largest x from which the end can still be reached at rest, a forward pass the fastest
    profile inside it. Each step is a closed-form one-dimensional linear program."""
    from scipy.interpolate import CubicSpline

    c = config
    n_q = len(qs)
    spline = CubicSpline(np.linspace(0.0, 1.0, n_q), qs, bc_type="not-a-knot")
    N = int(np.clip(n_q, max(3, int(c.toppra_gridpoints)), 400))     # finer for a finely sampled path
    grid = np.linspace(0.0, 1.0, N)
    d1, d2 = spline(grid, 1), spline(grid, 2)                                    # (N, 7)
    v_max = np.asarray(limits.v_max, float) * c.velocity_margin
    a_max = np.asarray(limits.a_max, float) * c.acceleration_margin
    with np.errstate(divide="ignore"):
        x_max = np.min((v_max / np.maximum(np.abs(d1), 1e-12)) ** 2, axis=1)
    x_max = np.minimum(x_max, _path_speed_bounds(p_path, a, b, p_tissue, c, grid, s_line) ** 2)
    ds = grid[1] - grid[0]
    h = 2.0 * ds
    # Interval k (grid k -> k+1): rows alpha u + beta x_k in [-a, a], at s_k (alpha = q'_k, beta = q''_k)
    # and at s_k+1 (x_k+1 = x_k + h u: alpha = q'_k+1 + h q''_k+1, beta = q''_k+1).
    al = np.concatenate((d1[:-1], d1[1:] + h * d2[1:]), axis=1)                 # (N-1, 14)
    be = np.concatenate((d2[:-1], d2[1:]), axis=1)
    am = np.concatenate((a_max, a_max))[None, :].repeat(N - 1, axis=0)
    pos = al > 1e-12
    neg = al < -1e-12
    zero = ~(pos | neg)
    safe = np.where(zero, 1.0, al)
    # u >= lam x + mu (lower lines), u <= eta x + nu (upper lines); rows with alpha = 0 bound x alone.
    lam = np.where(pos, -be / safe, np.where(neg, -be / safe, 0.0))
    mu = np.where(pos, -am / safe, np.where(neg, am / safe, -np.inf))
    eta = lam
    nu = np.where(pos, am / safe, np.where(neg, -am / safe, np.inf))
    with np.errstate(divide="ignore", invalid="ignore"):
        x_zero = np.where(zero & (np.abs(be) > 1e-12), am / np.abs(be), np.inf).min(axis=1)
    x_hi = np.minimum(x_max[:-1], x_zero)
    x_lo = np.zeros(N - 1)
    # Every lower line below every upper line, and u >= -x / h (x_k+1 >= 0) below every upper line.
    finite_mu = np.isfinite(mu)
    for cc, dd in ((lam[:, :, None] - eta[:, None, :], nu[:, None, :] - mu[:, :, None]),
                   ((-1.0 / h - eta)[:, None, :], nu[:, None, :])):
        ok = np.isfinite(dd) & (finite_mu[:, :, None] if cc.shape[1] > 1 else True)
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = dd / cc
        up = np.where(ok & (cc > 1e-12), bound, np.inf).reshape(N - 1, -1).min(axis=1)
        lo = np.where(ok & (cc < -1e-12), bound, -np.inf).reshape(N - 1, -1).max(axis=1)
        x_hi = np.minimum(x_hi, up)
        x_lo = np.maximum(x_lo, lo)
    if np.any(x_lo > x_hi + 1e-12):
        return None
    # Backward: K_k, the largest x_k from which rest at the end is reachable. A lower line r against
    # x_k+1 <= K reads cr x_k <= K / h - mu (cr = lam + 1 / h): an upper bound (K / h - mu) / cr on x_k
    # where cr > 0, a lower bound where cr < 0.
    cr = lam + 1.0 / h
    upr = finite_mu & (cr > 1e-12)
    lwr = finite_mu & (cr < -1e-12)
    safe_cr = np.where(upr | lwr, cr, 1.0)
    a_up = np.where(upr, 1.0 / (h * safe_cr), 0.0)
    b_up = np.where(upr, -mu / safe_cr, np.inf)
    K = np.zeros(N)
    for k in range(N - 2, -1, -1):
        K[k] = min(x_hi[k], float(np.min(a_up[k] * K[k + 1] + b_up[k])))
    K[0] = 0.0                                                                   # start at rest
    low = np.where(lwr, (K[1:, None] / h - np.where(lwr, mu, 0.0)) / safe_cr, -np.inf).max(axis=1)
    if np.any(K[:-1] < np.maximum(x_lo, low) - 1e-12) or np.any(K < 0.0):
        return None
    # Forward: the largest sddot keeping x_k+1 controllable (x_k+1 <= K_k+1 is the coupling's upper line).
    x = np.zeros(N)
    for k in range(N - 1):
        x[k + 1] = min(max(x[k] + h * float(np.min(eta[k] * x[k] + nu[k])), 0.0), K[k + 1])
    if x[1] <= 0.0 and N > 2:
        return None
    return PhaseTrajectory(spline, grid, x)


def time_scale_phase(qs: np.ndarray, p_path: np.ndarray, a: np.ndarray, b: np.ndarray, p_tissue: np.ndarray,
                     config: PlannerConfig, joint_constraints: list, limits=None, s_line=None):
    """Time scaling of one phase's joint path, at rest at both ends: :func:`topp_phase` when ``limits``
    are given, else toppra with ``joint_constraints`` (:func:`joint_limit_constraints`).

    Args:
        qs: (N, 7) joint path (rad) along the phase's ptsd samples; p_path: (N, 3) their tip positions, m.
        a, b: the phase's start and end ptsd (their angle change bounds the tip's angular speed).
        p_tissue: (3,) where the tip is near tissue (the lower speed limit within config.near_tissue_m), m.
        config: PlannerConfig. s_line: (N,) where each sample lies on the ptsd line (default: evenly).
    Returns:
        The trajectory (callable t -> q, with derivatives; ``duration`` s), or None when none is found.
    """
    if limits is not None:
        return topp_phase(qs, p_path, a, b, p_tissue, config, limits, s_line)
    import toppra as ta
    import toppra.algorithm as algo

    c = config
    ss = np.linspace(0.0, 1.0, len(qs))
    path = ta.SplineInterpolator(ss, qs)
    grid = np.linspace(0.0, 1.0, c.toppra_gridpoints)
    bounds = _path_speed_bounds(p_path, a, b, p_tissue, c, grid)

    def sd_max(s, grid=grid, bounds=bounds):
        return float(bounds[min(int(round(s * (len(grid) - 1))), len(grid) - 1)])

    cons = joint_constraints + [_path_speed_constraint(sd_max, 7)]
    inst = algo.TOPPRA(cons, path, gridpoints=grid, parametrizer="ParametrizeSpline")
    return inst.compute_trajectory(0.0, 0.0)
