"""The planner's Newton iteration in C++ (systems/native/rcm_kernels.cpp) against fastkin's numpy one: the same
rows converge, to the same configurations and tangents (to rounding), for every option the planner uses."""

import numpy as np
import pytest
from native_build import native_kernels_or_skip

from lapclip.models.robot import Q_HOME, MakePandaPlant
from lapclip.systems.rcm import fastkin


@pytest.fixture(scope="module")
def kin():
    native_kernels_or_skip()
    plant, _, _ = MakePandaPlant()
    return fastkin.BatchKinematics(plant, np.array([0.5, 0.0, 0.3]))


def _problem(kin, n, seed, spread=0.15):
    rng = np.random.default_rng(seed)
    Q_goal = Q_HOME + rng.normal(0, 0.4, (n, 7))
    R_d, p_d, _ = kin.tip_poses(Q_goal)
    Q0 = Q_goal + rng.normal(0, spread, (n, 7))
    return Q0, R_d, p_d, Q_goal


CASES = [
    dict(joint=2),
    dict(joint=2, tangents=True),
    dict(joint=2, damping=1e-3, iterations=20),
    dict(joint=-1),
    dict(joint=4, groups=np.repeat(np.arange(5), 6)),
    dict(joint=2, step_tol=1e-4, tangents=True),
    dict(joint=2, give_up_stalled=True, give_up_after=1),
]


@pytest.mark.parametrize("case", range(len(CASES)))
def test_native_newton_matches_numpy(kin, case):
    kw = dict(CASES[case])
    joint = kw.pop("joint")
    Q0, R_d, p_d, Q_goal = _problem(kin, 30, case)
    value = Q_goal[:, max(joint, 0)]
    ref = fastkin.solve_poses(kin, Q0, R_d, p_d, joint, value, native=False, **kw)
    got = fastkin.solve_poses(kin, Q0, R_d, p_d, joint, value, **kw)
    assert len(got) == len(ref)
    assert np.array_equal(got[1], ref[1])
    assert 0 < ref[1].sum()
    np.testing.assert_allclose(got[0], ref[0], atol=1e-9)
    for a, b in zip(got[2:4], ref[2:4]):
        fin = np.isfinite(b)
        assert np.array_equal(np.isfinite(a), fin)
        np.testing.assert_allclose(a[fin], b[fin], rtol=1e-6, atol=1e-12)
    if kw.get("tangents"):
        assert np.array_equal(np.isnan(got[4]), np.isnan(ref[4]))
        np.testing.assert_allclose(np.nan_to_num(got[4]), np.nan_to_num(ref[4]), atol=1e-8)


def test_native_newton_refuses_bad_shapes(kin):
    Q0, R_d, p_d, Q_goal = _problem(kin, 4, 0)
    with pytest.raises(ValueError, match="shapes"):
        fastkin.solve_poses(kin, Q0, R_d[:3], p_d, 2, Q_goal[:, 2])
