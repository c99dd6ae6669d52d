"""The ptsd paths of a clip plan and their time scaling (docs/reference/rcm-math.md; the planner: planner.py).

Each phase of a plan is a straight line in ptsd space (pan, tilt, spin in rad, depth in m), so every
pose on it passes through the RCM. :func:`sample_ptsd_line` samples such a line finely enough for the
diff-IK; :func:`time_scale_phase` time-parameterizes the phase's joint path with toppra (start and end at
rest), under the joint velocity and acceleration limits (:func:`joint_limit_constraints`, with the
planner's margins) and a tip speed limit that is lower near tissue.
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


def time_scale_phase(qs: np.ndarray, p_path: np.ndarray, a: np.ndarray, b: np.ndarray, p_tissue: np.ndarray,
                     config: PlannerConfig, joint_constraints: list):
    """toppra time scaling of one phase's joint path, at rest at both ends.

    Args:
        qs: (N, 7) joint path (rad) along the phase's ptsd samples; p_path: (N, 3) their tip positions, m.
        a, b: the phase's start and end ptsd (their angle change bounds the tip's angular speed).
        p_tissue: (3,) where the tip is near tissue (the lower speed limit within config.near_tissue_m), m.
        config: PlannerConfig. joint_constraints: :func:`joint_limit_constraints`.
    Returns:
        The toppra trajectory (callable t -> q, with derivatives; ``duration`` s), or None when toppra
        finds no time scaling.
    """
    import toppra as ta
    import toppra.algorithm as algo

    c = config
    ss = np.linspace(0.0, 1.0, len(qs))
    path = ta.SplineInterpolator(ss, qs)
    # Path-speed bound from the tip speed and angular speed limits (ptsd lines: constant rates).
    dp = np.linalg.norm(np.diff(p_path, axis=0), axis=1) * (len(qs) - 1)      # |dp/ds| per segment
    d_tissue = np.linalg.norm(p_path - p_tissue, axis=1)
    dang = max(abs(b[0] - a[0]), abs(b[1] - a[1]), abs(b[2] - a[2]))
    sd_rot = c.tip_angular_speed_max / dang if dang > 1e-9 else np.inf

    def sd_max(s, dp=dp, d_tissue=d_tissue, n=len(qs) - 1, sd_rot=sd_rot):
        k = min(int(s * n), n - 1)
        near = min(d_tissue[k], d_tissue[k + 1]) < c.near_tissue_m
        v = c.tip_speed_near_tissue if near else c.tip_speed_max
        sd = v / dp[k] if dp[k] > 1e-12 else np.inf
        return min(sd, sd_rot, 1e3)

    cons = joint_constraints + [_path_speed_constraint(sd_max, 7)]
    grid = np.linspace(0.0, 1.0, c.toppra_gridpoints)
    inst = algo.TOPPRA(cons, path, gridpoints=grid, parametrizer="ParametrizeSpline")
    return inst.compute_trajectory(0.0, 0.0)
