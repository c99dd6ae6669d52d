"""The planner's search: batched kinematics, the held-joint Newton, the time scaling, exact spins where the
diff-IK tracking needs a fallback, the certificate's fast refusal, the IK cache and the spin tolerance."""

import time

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.diagrams.experiments.bench_rcm import (
    bench_trocar,
    spin_offset_rad,
    sweep_targets,
    unreachable_targets,
)
from lapclip.models.robot import Q_HOME, MakePandaPlant, PandaLimits
from lapclip.systems.localizer.targets import clip_rotation
from lapclip.systems.rcm.config import PlannerConfig
from lapclip.systems.rcm.fastkin import BatchKinematics, solve_poses
from lapclip.systems.rcm.kinematics import RcmKinematics
from lapclip.systems.rcm.paths import joint_limit_constraints, time_scale_phase, topp_phase
from lapclip.systems.rcm.planner import ClipPlanner
from lapclip.systems.rcm.ptsd import wrap_angle
from lapclip.systems.rcm.searchplan import ORDERS

X_WR = bench_trocar()
LIM = PandaLimits()


def sweep_target(i):
    name, p, t = list(sweep_targets(X_WR))[i]
    R, _ = clip_rotation(t, p - X_WR.translation())
    return name, RigidTransform(RotationMatrix(R), p)


@pytest.fixture(scope="module")
def plant():
    return MakePandaPlant()[0]


@pytest.fixture(scope="module")
def planner(plant):
    return ClipPlanner(plant, X_WR)


def test_batch_kinematics_matches_drake(plant):
    bk = BatchKinematics(plant, X_WR.translation())
    rk = RcmKinematics(plant, X_WR.translation())
    Q = Q_HOME + np.random.default_rng(3).normal(0.0, 0.6, (12, 7))
    R, p, J = bk.tip_and_jacobian(Q)
    R2, p2, rcm = bk.tip_poses(Q)
    for k in range(len(Q)):
        st = rk.evaluate(Q[k])
        np.testing.assert_allclose(R[k], st.R_WT, atol=1e-12)
        np.testing.assert_allclose(p[k], st.p_WT, atol=1e-12)
        np.testing.assert_allclose(J[k], st.J_T, atol=1e-12)
        np.testing.assert_allclose(R2[k], st.R_WT, atol=1e-12)
        assert rcm[k] == pytest.approx(st.rcm_error, abs=1e-12)


def test_held_joint_newton_and_self_motion_tangent(plant):
    bk = BatchKinematics(plant, X_WR.translation())
    Q_true = Q_HOME + np.random.default_rng(4).normal(0.0, 0.2, (6, 7))
    R, p, _ = bk.tip_poses(Q_true)
    seed = Q_true + 0.05
    seed[:, 2] = Q_true[:, 2]
    Q, ok, e_p, e_r, T = solve_poses(bk, seed, R, p, 2, Q_true[:, 2], iterations=10, tol_m=1e-9, tol_rad=1e-8,
                                     tangents=True)
    assert ok.all() and e_p.max() < 1e-9 and e_r.max() < 1e-8
    np.testing.assert_allclose(Q[:, 2], Q_true[:, 2], atol=1e-12)         # the held joint stays
    np.testing.assert_allclose(Q, Q_true, atol=1e-6)                       # locally unique with it held
    _, _, J = bk.tip_and_jacobian(Q)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", J, T), 0.0, atol=1e-8)   # the tip does not move
    np.testing.assert_allclose(T[:, 2], 1.0)
    # A pose no configuration reaches (2 m away) does not converge, and says so.
    far = p + np.array([2.0, 0.0, 0.0])
    _, ok, _, _ = solve_poses(bk, seed, R, far, 2, Q_true[:, 2], iterations=10)
    assert not ok.any()


def test_own_time_scaling_matches_toppra_and_respects_limits(plant):
    bk = BatchKinematics(plant, X_WR.translation())
    s = np.linspace(0.0, 1.0, 25)[:, None]
    qs = Q_HOME + s * np.array([0.4, -0.3, 0.2, 0.3, -0.5, 0.2, 0.6]) + 0.1 * np.sin(3 * s)
    _, p_path, _ = bk.tip_poses(qs)
    a = b = np.zeros(4)                                   # no ptsd rotation bound
    c = PlannerConfig(tip_speed_max=10.0, tip_speed_near_tissue=10.0)
    mine = topp_phase(qs, p_path, a, b, p_path[-1], c, LIM)
    ref = time_scale_phase(qs, p_path, a, b, p_path[-1], c, joint_limit_constraints(LIM, c))
    assert mine is not None and ref is not None
    assert mine.duration == pytest.approx(ref.duration, rel=0.05)
    ts = np.linspace(0.0, mine.duration, 2000)
    np.testing.assert_allclose(mine(ts[:1]), qs[:1], atol=1e-12)
    np.testing.assert_allclose(mine(ts[-1:]), qs[-1:], atol=1e-9)
    assert np.abs(mine(ts[[0, -1]], 1)).max() < 1e-9                     # at rest at both ends
    # Enforced at the grid points (as toppra does): between them within a hair of the margin.
    assert np.max(np.abs(mine(ts, 1)) / (LIM.v_max * c.velocity_margin)) <= 1.01
    assert np.max(np.abs(mine(ts, 2)) / (LIM.a_max * c.acceleration_margin)) <= 1.05


def test_exact_spin_where_the_diff_ik_tracking_needs_a_fallback(planner):
    """(0.60, -0.02, 0.025) with the vessel at 90 deg: the diff-IK tracking of the straight ptsd path finds
    no joint path at either exact spin in any order of motions (the former planner then turned the jaws
    up to 10 deg off); the search plans it at the exact spin, verified."""
    name, X = sweep_target(26)
    assert name.startswith("(0.60,-0.02,0.025)  90deg")
    st = planner.kin.evaluate(Q_HOME)
    ptsd0, _ = planner.ptsd_of(st.R_WT, st.p_WT)
    ptsd_t, _ = planner.ptsd_of(X.rotation().matrix(), X.translation(), ptsd_ref=ptsd0)
    for base in (ptsd_t[2], wrap_angle(ptsd_t[2] + np.pi, ptsd0[2])):
        for order in ORDERS:
            x = ptsd_t.copy()
            x[2] = base
            assert not planner._plan_with_spin(Q_HOME, ptsd0, x, None, "", -1, X, order=order).ok
    plan = planner.plan_clip(Q_HOME, X)
    assert plan.ok, plan.reason
    assert plan.verification["planner"] == "search" and plan.verification["spin_offset_rad"] == 0.0
    assert spin_offset_rad(plan.X_WT_target.rotation().matrix(), X.rotation().matrix()) < 1e-3
    v = plan.verification
    assert v["max_velocity_ratio"] <= 1.0 and v["max_acceleration_ratio"] <= 1.0
    assert v["max_rcm_error_m"] <= planner.config.max_rcm_error_m and v["min_joint_limit_margin_rad"] >= 0.0
    assert np.max(np.abs(np.diff(plan.q, axis=0))) < 0.05                 # no jump between 20 ms samples
    _, p, _ = planner.kin.tip_and_rcm(plan.q[-1])
    assert np.linalg.norm(p - X.translation()) < 0.1e-3


def test_unreachable_target_refused_fast_with_the_certificate(plant):
    planner = ClipPlanner(plant, X_WR)
    for X in unreachable_targets(X_WR):
        t0 = time.perf_counter()
        plan = planner.plan_clip(Q_HOME, X)
        dt = time.perf_counter() - t0
        assert not plan.ok
        assert plan.reason.startswith("unreachable: no joint configuration within the joint limits"), plan.reason
        assert "within 10 deg" in plan.reason
        assert dt < 1.0, dt                  # tens of ms on the bench machine (plan_sweep's refusal_ms_max)


def test_ik_cache_reuse_gives_the_same_plan(plant):
    """A target that needs the certificate (the vessel at 90 deg): planned again by the same planner, the
    certificate's answer comes from the cache and the plan is the same; a fresh planner plans it the same."""
    _, X = sweep_target(2)
    warm = ClipPlanner(plant, X_WR)
    first = warm.plan_clip(Q_HOME, X)
    hits = warm.ik_cache.hits
    again = warm.plan_clip(Q_HOME, X)
    assert first.ok and again.ok
    assert warm.ik_cache.hits > hits
    np.testing.assert_array_equal(again.q, first.q)
    np.testing.assert_array_equal(again.t_s, first.t_s)
    fresh = ClipPlanner(plant, X_WR).plan_clip(Q_HOME, X)
    np.testing.assert_array_equal(fresh.q, first.q)


def test_spin_tolerance_only_where_no_exact_pose_exists(planner):
    """(0.63, -0.02, 0.025) with the vessel at 90 deg: no joint configuration puts the jaws at the exact spin
    (either way round); the plan closes the jaws within spin_tolerance_rad of it and says by how much."""
    _, X = sweep_target(50)
    st = planner.kin.evaluate(Q_HOME)
    ptsd0, _ = planner.ptsd_of(st.R_WT, st.p_WT)
    ptsd_t, _ = planner.ptsd_of(X.rotation().matrix(), X.translation(), ptsd_ref=ptsd0)
    per, _ = planner.certificate(ptsd_t, [ptsd_t[2], ptsd_t[2] + np.pi], Q_HOME)
    assert not per.any()
    plan = planner.plan_clip(Q_HOME, X)
    assert plan.ok, plan.reason
    off = plan.verification["spin_offset_rad"]
    assert 0.0 < abs(off) <= planner.config.spin_tolerance_rad + 1e-9
    got = spin_offset_rad(plan.X_WT_target.rotation().matrix(), X.rotation().matrix())
    assert got == pytest.approx(abs(off), abs=1e-6)
