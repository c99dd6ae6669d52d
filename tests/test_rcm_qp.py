"""RCM diff-IK QP: Jacobian helpers, constraint satisfaction on random configurations, oracle agreement."""

import numpy as np
import pytest
from pydrake.solvers import ClarabelSolver, MathematicalProgram

from lapclip.diagrams.experiments.bench_rcm import bench_trocar
from lapclip.models.robot import Q_HOME, MakePandaPlant, PandaLimits
from lapclip.systems.rcm.kinematics import RcmKinematics
from lapclip.systems.rcm.qp import RcmQp, lateral_basis, rcm_point_error

LIM = PandaLimits()


@pytest.fixture(scope="module")
def kin():
    plant, _, _ = MakePandaPlant()
    return RcmKinematics(plant, bench_trocar().translation())


def _random_q(rng, n, spread=0.3):
    """Configurations around Q_HOME, inside the joint limits (the shaft may be far from the trocar)."""
    qs = Q_HOME + rng.uniform(-spread, spread, (n, 7))
    return np.clip(qs, LIM.q_min + 0.05, LIM.q_max - 0.05)


@pytest.fixture(scope="module")
def through_trocar_qs():
    """Random configurations with the shaft through the trocar (random ptsd, solved by the planner's
    diff-IK from Q_HOME), then perturbed by up to 0.5 mrad so the RCM error is small but not zero."""
    from lapclip.systems.rcm.planner import ClipPlanner

    plant, _, _ = MakePandaPlant()
    planner = ClipPlanner(plant, bench_trocar())
    rng = np.random.default_rng(4)
    st = planner.kin.evaluate(Q_HOME)
    x0, _ = planner.ptsd_of(st.R_WT, st.p_WT)
    qs = []
    while len(qs) < 30:
        x = x0 + np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(-0.5, 0.5),
                           rng.uniform(0.0, 0.12)])
        q, e_p, _, e_rcm = planner.ik_to_pose(Q_HOME, *planner.pose_of(x))
        if e_p < 1e-4 and e_rcm < 1e-5:
            qs.append(q + rng.uniform(-5e-4, 5e-4, 7))
    return np.array(qs)


def test_lateral_basis_is_orthonormal_and_perpendicular():
    rng = np.random.default_rng(0)
    for n in list(rng.normal(size=(200, 3))) + [np.array([1.0, 0, 0]), np.array([0, 0, -1.0])]:
        n = n / np.linalg.norm(n)
        B = lateral_basis(n)
        np.testing.assert_allclose(B @ B.T, np.eye(2), atol=1e-12)
        np.testing.assert_allclose(B @ n, 0.0, atol=1e-12)


def test_rcm_point_error_geometry():
    n = np.array([0.0, 0.0, -1.0])
    lam, p_P, e = rcm_point_error(np.array([0.01, 0.0, 0.1]), n, np.array([0.0, 0.0, 0.24]))
    assert lam == pytest.approx(-0.14)
    np.testing.assert_allclose(p_P, [0.01, 0.0, 0.24])
    np.testing.assert_allclose(e, [-0.01, 0.0, 0.0])


def test_kinematics_jacobians_match_finite_differences(kin):
    rng = np.random.default_rng(1)
    h = 1e-6
    for q in _random_q(rng, 5):
        st = kin.evaluate(q)
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            a, b = kin.evaluate(q + dq), kin.evaluate(q - dq)
            np.testing.assert_allclose(st.J_T[3:, i], (a.p_WT - b.p_WT) / (2 * h), atol=1e-6)
            # Shaft point at lam (held): p_S + lam n.
            pa = kin.X_WT(q + dq)  # noqa: F841 (keeps the context in use like the controller)
            pS_a = a.p_WT - a.R_WT @ kin.R_ST.T @ kin.p_ST + st.lam * a.n_W
            pS_b = b.p_WT - b.R_WT @ kin.R_ST.T @ kin.p_ST + st.lam * b.n_W
            np.testing.assert_allclose(st.J_P[:, i], (pS_a - pS_b) / (2 * h), atol=1e-6)


def _oracle(J_T, V, J_P, B, e, q, qp: RcmQp, q_nom):
    prog = MathematicalProgram()
    v = prog.NewContinuousVariables(7, "v")
    Q = np.diag(qp.Q)
    H = J_T.T @ Q @ J_T + (qp.eps + qp.w_c) * np.eye(7)
    g = -J_T.T @ Q @ V - qp.w_c * qp.k_c * (q_nom - q)
    prog.AddQuadraticCost(H, g, v, is_convex=True)
    prog.AddLinearEqualityConstraint(B @ J_P, qp.k_rcm * B @ e / qp.dt, v)
    lo, hi = qp.bounds(q)
    prog.AddBoundingBoxConstraint(lo, hi, v)
    res = ClarabelSolver().Solve(prog)
    assert res.is_success()
    return res.GetSolution(v), (lambda x: 0.5 * x @ H @ x + g @ x)


def test_constraints_hold_and_oracle_agrees_on_random_configurations(kin, through_trocar_qs):
    rng = np.random.default_rng(2)
    qp = RcmQp(LIM.q_min, LIM.q_max, LIM.v_max, dt=1e-3, task_weight=[1, 1, 1, 100, 100, 100],
               centring_weight=1e-3, centring_gain=2.0, rcm_gain=0.2)
    active_bounds = 0
    for q in through_trocar_qs:
        st = kin.evaluate(q)
        V = np.concatenate((rng.normal(scale=0.5, size=3), rng.normal(scale=0.05, size=3)))
        if rng.uniform() < 0.3:
            V *= 40.0              # large requests make the speed bounds active
        q_nom = Q_HOME
        v, status = qp.solve(st.J_T, V, st.J_P, st.B, st.e_W, q, q_nominal=q_nom)
        assert v is not None, status
        lo, hi = qp.bounds(q)
        assert np.all(v >= lo - 1e-5) and np.all(v <= hi + 1e-5)
        active_bounds += int(np.any(np.isclose(v, lo, atol=1e-4) | np.isclose(v, hi, atol=1e-4)))
        # RCM rows: B J_P v = k B e / dt (to solver tolerance, in m/s).
        np.testing.assert_allclose(st.B @ st.J_P @ v, qp.k_rcm * st.B @ st.e_W / qp.dt, atol=1e-5)
        v_ref, cost = _oracle(st.J_T, V, st.J_P, st.B, st.e_W, q, qp, q_nom)
        # Same optimum: the cost agrees closely; the tip twist (well conditioned) agrees, the joint
        # velocities agree to the looser accuracy of the weakly weighted null-space direction.
        assert cost(v) - cost(v_ref) <= 1e-5 * max(1.0, abs(cost(v_ref)))
        np.testing.assert_allclose(st.J_T @ v, st.J_T @ v_ref, atol=1e-3 * max(1.0, np.abs(V).max()))
        np.testing.assert_allclose(v, v_ref, atol=2e-2 * max(1.0, np.abs(v_ref).max()))
    assert active_bounds > 0   # the comparison covered active bounds too


def test_bounds_combine_speed_and_position_limits():
    qp = RcmQp(LIM.q_min, LIM.q_max, LIM.v_max, dt=1e-3)
    q = Q_HOME.copy()
    q[3] = LIM.q_max[3] - 1e-4              # 0.1 mrad below the joint-4 limit
    lo, hi = qp.bounds(q)
    assert hi[3] == pytest.approx(0.1, rel=1e-6)
    assert lo[3] == pytest.approx(-LIM.v_max[3])
    q[3] = LIM.q_max[3] + 0.01              # outside: the only feasible velocity is back, at full speed
    lo, hi = qp.bounds(q)
    assert lo[3] == hi[3] == pytest.approx(-LIM.v_max[3])
    assert np.all(lo <= hi)


def test_rcm_error_is_removed_over_steps(kin):
    """Integrating the QP with zero task twist drives a displaced shaft back onto the trocar point."""
    qp = RcmQp(LIM.q_min, LIM.q_max, LIM.v_max, dt=1e-3, rcm_gain=0.2, centring_weight=0.0)
    q = Q_HOME.copy()
    q[0] += 0.004                            # pushes the shaft sideways at the trocar
    e0 = kin.evaluate(q).rcm_error
    assert e0 > 5e-4
    for _ in range(60):
        st = kin.evaluate(q)
        v, status = qp.solve(st.J_T, np.zeros(6), st.J_P, st.B, st.e_W, q, q_nominal=q)
        assert v is not None, status
        q = q + v * 1e-3
    assert kin.evaluate(q).rcm_error < 1e-3 * e0


def test_rcm_consistent_twist_is_tracked(kin):
    """A twist that keeps the RCM (pure insertion along the shaft) is reproduced exactly."""
    qp = RcmQp(LIM.q_min, LIM.q_max, LIM.v_max, dt=1e-3, centring_weight=1e-6)
    st = kin.evaluate(Q_HOME)
    V = np.concatenate((np.zeros(3), 0.01 * st.n_W))   # 10 mm/s along the shaft
    # (e = 0: no lateral correction requested; Q_HOME's own 0.02 mm RCM error would add one.)
    v, _ = qp.solve(st.J_T, V, st.J_P, st.B, np.zeros(3), Q_HOME, q_nominal=Q_HOME)
    np.testing.assert_allclose(st.J_T @ v, V, atol=2e-5)


def test_a_ctrl_c_inside_the_solve_is_an_interrupt_not_a_qp_failure(kin, monkeypatch):
    """OSQP catches a SIGINT that lands inside its solve and answers "interrupted": the QP raises
    KeyboardInterrupt (the procedure then ends as interrupted), where a real failure returns (None, status)."""
    qp = RcmQp(LIM.q_min, LIM.q_max, LIM.v_max, dt=1e-3)
    st = kin.evaluate(Q_HOME)
    args = (st.J_T, np.zeros(6), st.J_P, st.B, st.e_W, Q_HOME)
    assert qp.solve(*args)[0] is not None

    class Solver:  # OSQP as seen by RcmQp, answering a given status
        def __init__(self, status):
            self.info = type("Info", (), {"status": status, "iter": 3})()
            self.solution = type("Solution", (), {"x": np.zeros(7)})()

        def update_data_vec(self, **_):
            pass

        def update_data_mat(self, **_):
            pass

        def solve(self, raise_error=False):
            return self

        def update(self, **_):
            pass

        x = np.zeros(7)

    def answer(status):
        monkeypatch.setattr(qp, "_ext" if qp._ext is not None and qp._v_finite else "_solver", Solver(status))

    answer("interrupted")
    with pytest.raises(KeyboardInterrupt):
        qp.solve(*args)
    monkeypatch.undo()
    answer("primal infeasible")
    v, status = qp.solve(*args)
    assert v is None and status == "primal infeasible"
