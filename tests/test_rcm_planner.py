"""Clip planner: phases, RCM-respecting joint paths, time scaling, verification and rejection."""

import numpy as np
import pytest
from pydrake.math import RigidTransform

from lapclip.diagrams.experiments.bench_rcm import (
    TYPICAL_POINTS_W,
    bench_trocar,
    clip_pose_through_trocar,
    typical_targets,
)
from lapclip.models.robot import Q_HOME, MakePandaPlant, PandaLimits
from lapclip.systems.rcm.config import PlannerConfig
from lapclip.systems.rcm.planner import ClipPlanner, plan_clip, plan_retract

X = np.array([1.0, 0.0, 0.0])
Y = np.array([0.0, 1.0, 0.0])
LIM = PandaLimits()
X_WR = bench_trocar()                  # the bench trocar, through which Q_HOME passes the shaft
Z_R = X_WR.rotation().matrix()[:, 2]   # insertion direction


def reachable_target(planner, p_WT):
    """Clip pose at p_WT with the shaft through the trocar and a jaw normal (W y, else W x) that the
    arm reaches from Q_HOME in the paper's order of motions, at the exact spin (or the jaw-symmetric one)."""
    for normal in (Y, X):
        T = clip_pose_through_trocar(np.asarray(p_WT, float), normal, X_WR)
        plan = planner.plan_clip(Q_HOME, T)
        if plan.ok and str(plan.phase[0]) == "approach":
            z = plan.X_WT_target.rotation().col(2) @ T.rotation().col(2)
            y = abs(plan.X_WT_target.rotation().col(1) @ T.rotation().col(1))
            if z > 1 - 1e-6 and y > 1 - 1e-6:
                return T
    pytest.fail(f"no jaw orientation reachable at {p_WT}")


@pytest.fixture(scope="module")
def plant():
    return MakePandaPlant()[0]


@pytest.fixture(scope="module")
def planner(plant):
    return ClipPlanner(plant, X_WR)


@pytest.fixture(scope="module")
def target(planner):
    return reachable_target(planner, [0.60, 0.02, 0.04])


@pytest.fixture(scope="module")
def good_plan(planner, target):
    return planner.plan_clip(Q_HOME, target, vessel="cystic_duct", index=1)


def test_plan_reaches_target_through_the_trocar(planner, good_plan, target):
    plan = good_plan
    assert plan.ok, plan.reason
    c = planner.config
    # Phases in order, each present.
    names = [str(p) for p in plan.phase]
    firsts = sorted(("approach", "align", "insert"), key=names.index)
    # The paper's order, or the spin first where the tool is (then pan/tilt to the waypoint); each phase
    # one contiguous stretch; the insertion last.
    assert firsts in (["approach", "align", "insert"], ["align", "approach", "insert"])
    runs = [n for k, n in enumerate(names) if k == 0 or names[k - 1] != n]
    assert runs == firsts
    assert names[-1] == "insert"
    # Ends at the target (the tip pose of the last joint sample).
    R, p, rcm = planner.kin.tip_and_rcm(plan.q[-1])
    assert np.linalg.norm(p - target.translation()) < 0.1e-3
    assert plan.t_insert_end_s == pytest.approx(plan.duration_s)
    # Verified against the true limits.
    v = plan.verification
    assert v["max_rcm_error_m"] <= c.max_rcm_error_m
    assert v["max_velocity_ratio"] <= 1.0 and v["max_acceleration_ratio"] <= 1.0
    assert v["min_joint_limit_margin_rad"] > 0.0
    # Independent check of the stored samples: RCM at every sample, finite-difference speeds.
    errs = [planner.kin.tip_and_rcm(q)[2] for q in plan.q]
    assert max(errs) <= 0.5e-3
    qd = np.diff(plan.q, axis=0) / np.diff(plan.t_s)[:, None]
    assert np.all(np.abs(qd) <= LIM.v_max)
    np.testing.assert_allclose(plan.q[0], Q_HOME)
    # Spin is finished before insertion: during "insert" the tip moves along the shaft only.
    ins = np.array([n == "insert" for n in names])
    R_ins = plan.R_WT[ins]
    assert np.max(np.abs(R_ins - R_ins[-1])) < 1e-3
    # Slow near tissue: the insertion (all within 3 cm of the target) keeps the near-tissue speed.
    speed = np.linalg.norm(np.diff(plan.p_WT[ins], axis=0), axis=1) / np.diff(plan.t_s[ins])
    assert speed.max() <= 1.2 * c.tip_speed_near_tissue
    # Depth of the waypoint: the insertion starts standoff_m before the target.
    d0 = np.linalg.norm(plan.p_WT[ins][0] - target.translation())
    assert d0 == pytest.approx(c.standoff_m, abs=1e-3)


def test_plan_is_deterministic_and_ids_differ(planner, target, good_plan):
    again = planner.plan_clip(Q_HOME, target, vessel="cystic_duct", index=1)
    assert again.plan_id != good_plan.plan_id                          # a new id per planning call
    assert again.plan_id.split("-")[-1] == good_plan.plan_id.split("-")[-1]   # same inputs hash
    assert again.plan_id.startswith("clip-cystic_duct-1-")
    np.testing.assert_array_equal(again.q, good_plan.q)
    other = planner.plan_clip(Q_HOME, reachable_target(planner, [0.60, -0.02, 0.04]))
    assert other.ok and other.plan_id != good_plan.plan_id


def test_functional_form_builds_a_planner(plant, target):
    plan = plan_clip(plant, Q_HOME, target, X_WR, PlannerConfig())
    assert plan.ok, plan.reason
    assert plan_clip(plant, Q_HOME, target).reason.startswith("X_WR")


def test_bad_input_gives_reasons_not_exceptions(planner, target):
    nan_pose = RigidTransform(target.rotation(), np.array([np.nan, 0.0, 0.04]))
    cases = {
        "NaN": planner.plan_clip(Q_HOME, nan_pose),
        "behind the trocar": planner.plan_clip(Q_HOME, RigidTransform(target.rotation(),
                                                                      X_WR.translation() - 0.06 * Z_R)),
        "ptsd limits": planner.plan_clip(Q_HOME, clip_pose_through_trocar(X_WR.translation() + 0.34 * Z_R, Y,
                                                                          X_WR)),
        "off the line through": planner.plan_clip(Q_HOME, RigidTransform(target.rotation(),
                                                                         target.translation() + [0.05, 0, 0])),
        "trocar (RCM error": planner.plan_clip(Q_HOME + 0.05, target),
        "7 finite": planner.plan_clip(np.array([np.nan] * 7), target),
        "RigidTransform": planner.plan_clip(Q_HOME, "not a pose"),
    }
    for needle, plan in cases.items():
        assert not plan.ok
        assert needle in plan.reason, (needle, plan.reason)
        assert len(plan.t_s) == 0 and plan.q.shape == (0, 7)


def test_verification_catches_joint_limit(plant, target):
    # Limits tighter than the motion needs (joint 1 may not move) and no margin in the IK box: the
    # joint path is still planned inside the real box, so lower the verified limit only.
    class Tight:
        def __init__(self, q_min, q_max):
            self.q_min, self.q_max, self.v_max, self.a_max = q_min, q_max, LIM.v_max, LIM.a_max

    planner = ClipPlanner(plant, X_WR, limits=LIM)
    plan = planner.plan_clip(Q_HOME, target)
    assert plan.ok
    rise = plan.q.max(axis=0) - plan.q[0]          # how far each joint climbs above its start
    moved = int(np.argmax(rise))
    assert rise[moved] > 0.02
    q_max = LIM.q_max.copy()
    q_max[moved] = plan.q[0, moved] + 0.5 * rise[moved]   # start inside, path crosses it
    tight = ClipPlanner(plant, X_WR, limits=Tight(LIM.q_min.copy(), q_max))
    tight.ik_qp.q_max = LIM.q_max.copy()   # let the path cross the (pretend) limit
    tight.ik_qp.q_min = LIM.q_min.copy()
    # The verification itself, on exactly that path (plan_clip would now look for another way round).
    Qd = np.gradient(plan.q, plan.t_s, axis=0)
    bad = tight._verify(plan.t_s, plan.q, Qd, np.gradient(Qd, plan.t_s, axis=0), plan.phase, plan.X_WT_target,
                        plan.p_WT[-1], None, "", -1, "test", plan.t_insert_end_s)
    assert not bad.ok
    assert f"joint limit exceeded: panda_joint{moved + 1}" in bad.reason
    # And the planner does not hand out a plan that crosses the limit: whatever it returns is inside it.
    other = tight.plan_clip(Q_HOME, target)
    assert not other.ok or other.q[:, moved].max() <= q_max[moved]


def test_verification_catches_velocity_and_acceleration(plant, target):
    fast = PlannerConfig(velocity_margin=3.0, acceleration_margin=3.0, tip_speed_max=10.0,
                         tip_speed_near_tissue=10.0, tip_angular_speed_max=100.0)
    plan = ClipPlanner(plant, X_WR, fast).plan_clip(Q_HOME, target)
    assert not plan.ok
    assert "limit exceeded" in plan.reason and ("velocity" in plan.reason or "acceleration" in plan.reason)


def test_verification_catches_collision_with_fake_scene(planner, target):
    # Fake scene: a tissue surface at z = 0.06 m in W; clearance = tip height above it.
    def scene_query(q):
        return planner.kin.tip_and_rcm(q)[1][2] - 0.06

    plan = planner.plan_clip(Q_HOME, target, scene_query)
    assert not plan.ok
    assert "collision" in plan.reason and "insert" in plan.reason
    assert plan.verification["min_clearance_m"] < 0.0
    clear = planner.plan_clip(Q_HOME, target, lambda q: 0.01)
    assert clear.ok and clear.verification["min_clearance_m"] == pytest.approx(0.01)
    nan_scene = planner.plan_clip(Q_HOME, target, lambda q: float("nan"))
    assert not nan_scene.ok and "collision" in nan_scene.reason


def test_retract_plan(planner, good_plan):
    plan = plan_retract(planner, good_plan.q[-1], vessel="cystic_duct", index=1)
    assert plan.ok, plan.reason
    assert set(plan.phase) == {"retract"}
    _, p_end, _ = planner.kin.tip_and_rcm(plan.q[-1])
    depth_end = np.linalg.norm(p_end - X_WR.translation())
    assert depth_end == pytest.approx(planner.config.retract_depth_m, abs=1e-4)
    assert plan.verification["max_rcm_error_m"] <= 0.5e-3
    # Leaving the tissue slowly: near-tissue speed limit (toppra may overshoot a little between grid points).
    assert 0.0 < plan.verification["max_tip_speed_near_tissue_m_s"] <= 1.2 * planner.config.tip_speed_near_tissue
    assert not planner.plan_retract(good_plan.q[-1], depth_m=0.5).ok      # deeper, not a retraction


def test_typical_targets_reachability(planner):
    """Each of the six typical clip points is reachable from Q_HOME through the trocar with at least one
    of the two jaw orientations (normal along W x or W y); every plan that fails says why. Which
    orientation works is the tool mounting's business: `lapclip reach` prints the table."""
    rows = {}
    for name, T in typical_targets(X_WR):
        rows[name] = planner.plan_clip(Q_HOME, T)
    assert len(rows) == 2 * len(TYPICAL_POINTS_W)
    for i in range(len(TYPICAL_POINTS_W)):
        plans = [p for n, p in rows.items() if n.startswith(f"p{i} ")]
        assert any(p.ok for p in plans), [p.reason for p in plans]
        for p in plans:
            assert p.ok or p.reason
            if p.ok:
                assert p.duration_s < 15.0 and p.verification["max_rcm_error_m"] <= 0.5e-3


def test_trocar_frame_orientation_does_not_change_the_motion(plant, target):
    """R's orientation only changes the ptsd coordinates: a trocar frame yawed about its axis and
    tilted by 0.15 rad gives a plan that reaches the same clip pose through the same point."""
    from pydrake.math import RotationMatrix

    from lapclip.systems.rcm.ptsd import rot_y, rot_z

    R = X_WR.rotation().matrix() @ rot_z(0.7) @ rot_y(0.15)
    X_WR_turned = RigidTransform(RotationMatrix(R), X_WR.translation())
    planner = ClipPlanner(plant, X_WR_turned)
    plan = planner.plan_clip(Q_HOME, target)
    assert plan.ok, plan.reason
    _, p, rcm = planner.kin.tip_and_rcm(plan.q[-1])
    assert np.linalg.norm(p - target.translation()) < 0.1e-3 and rcm < 1e-5


def test_reach_cli_hook(tmp_path, capsys):
    import argparse
    import json

    from lapclip.diagrams.cli.reach import add_reach_arguments, run_reach

    parser = argparse.ArgumentParser()
    add_reach_arguments(parser)
    out = tmp_path / "reach.json"
    rc = run_reach(parser.parse_args(["--json", str(out)]))
    rows = json.loads(out.read_text())
    assert len(rows) == 12 and sum(r["ok"] for r in rows) >= 6
    assert rc == (0 if all(any(r["ok"] for r in rows if r["name"].endswith(a)) for a in "xy") else 3)
    assert "normal y" in capsys.readouterr().out
    assert run_reach(parser.parse_args(["--json", str(tmp_path / "missing" / "r.json")])) == 1
