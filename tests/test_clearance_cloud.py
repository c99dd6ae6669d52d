"""Plan clearance from the capture: occupancy, shaft queries, the planner's refusal and its place."""

import time

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.diagrams.experiments.bench_rcm import bench_trocar, clip_pose_through_trocar
from lapclip.models.robot import Q_HOME, MakePandaPlant
from lapclip.systems.operator.gate_core import PlanRequest
from lapclip.systems.operator.planning import run_request
from lapclip.systems.rcm.cloud_clearance import (
    CloudClearance,
    clearance_summary,
    clearance_text,
    plan_clearances_mm,
    scene_query_for,
)
from lapclip.systems.rcm.config import CloudClearanceConfig, PlannerConfig
from lapclip.systems.rcm.occupancy import (
    JAW_BASE_M,
    SHAFT_RADIUS_M,
    Occupancy,
    behind,
    in_jaws,
    near_segment,
    occupancy_points,
    shaft_samples,
)
from lapclip.systems.rcm.planner import ClipPlanner
from lapclip.systems.types import Cloud, GateEvent

X_WR = bench_trocar()
CFG = CloudClearanceConfig()


def test_behind_extends_each_point_away_from_the_camera():
    p = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    out = behind(p, np.zeros(3), 0.01, 0.002)
    assert out.shape == (12, 3)
    np.testing.assert_allclose(out[-2], [0.0, 0.0, 1.01])
    np.testing.assert_allclose(out[-1], [1.01, 0.0, 0.0])
    assert behind(p, np.zeros(3), 0.0, 0.002).shape == (2, 3)


def test_masks_of_the_tool_and_of_the_vessel_between_the_jaws():
    pts = np.array([[0.0, 0.004, 0.5], [0.0, 0.02, 0.5], [0.0, 0.0, 1.2]])
    assert near_segment(pts, np.zeros(3), np.array([0, 0, 1.0]), 0.01).tolist() == [True, False, False]
    X_WT = RigidTransform(np.array([0.5, 0.0, 0.05]))     # T's y axis = W y: the vessel runs along W y
    vessel = np.array([[0.5, 0.003, 0.05], [0.5, 0.0, 0.053], [0.5, 0.03, 0.05], [0.5, 0.0, 0.07]])
    assert in_jaws(vessel, X_WT, 0.005, 0.004).tolist() == [True, True, False, False]


def test_shaft_clearance_is_the_distance_less_radius_and_margin_and_says_where():
    # A vertical shaft (T z = -W z) with the tip at the origin; the trocar 0.2 m above.
    R = RotationMatrix.MakeXRotation(np.pi).matrix()
    p_WR = np.array([0.0, 0.0, 0.2])
    obstacle = np.array([[0.012, 0.0, 0.05]])              # 12 mm from the axis, 50 mm behind the tip
    occ = Occupancy(obstacle, p_WR, CFG)
    found = occ.shaft_clearance(R[None], np.zeros((1, 3)))
    assert found.clearance_m == pytest.approx(0.012 - SHAFT_RADIUS_M - CFG.noise_margin_m, abs=1e-4)
    assert found.behind_tip_m == pytest.approx(0.05, abs=CFG.sample_spacing_m)
    np.testing.assert_allclose(found.obstacle_W, obstacle[0])
    # Samples near the trocar (the shaft's pivot) and outside the body are not checked.
    pts, checked, s = shaft_samples(R[None], np.zeros((1, 3)), p_WR, CFG)
    assert s[0] == pytest.approx(JAW_BASE_M)
    assert not checked[0, pts[0, :, 2] > 0.2 - CFG.trocar_clear_m + 1e-9].any() and checked[0, 0]
    far = Occupancy(np.array([[0.5, 0.0, 0.0]]), p_WR, CFG).shaft_clearance(R[None], np.zeros((1, 3)))
    assert far.clearance_m == pytest.approx(CFG.max_distance_m - SHAFT_RADIUS_M - CFG.noise_margin_m)
    assert Occupancy(np.zeros((0, 3)), p_WR, CFG).shaft_clearance(R[None], np.zeros((1, 3))).clearance_m == np.inf


def _rod_points(a, b, radius=0.003, n=200):
    """Surface points (M, 3) of a rod from a to b (W)."""
    d = (b - a) / np.linalg.norm(b - a)
    u = np.cross(d, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    t, phi = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 2 * np.pi, 12, endpoint=False))
    return (a + np.outer(t.ravel(), b - a) + radius * (np.outer(np.cos(phi.ravel()), u)
                                                        + np.outer(np.sin(phi.ravel()), v)))


@pytest.fixture(scope="module")
def planner():
    plant, _, _ = MakePandaPlant()
    return ClipPlanner(plant, X_WR, PlannerConfig())


TARGET = clip_pose_through_trocar(np.array([0.60, 0.02, 0.04]), np.array([0.0, 1.0, 0.0]), X_WR)


def _rod_across_the_approach(X_WT=TARGET, along=0.04):
    """A 6 mm rod 60 mm long across the shaft's line `along` m before the target."""
    p, z = X_WT.translation(), X_WT.rotation().matrix()[:, 2]
    c = p - along * z
    w = np.cross(z, [0.0, 0.0, 1.0])
    w /= np.linalg.norm(w)
    return c - 0.03 * w, c + 0.03 * w


def _cloud(points_W, capture_id=0):
    X_WC = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.6, 0.0, 1.0])   # looking down from 1 m
    return Cloud(points=X_WC.inverse().multiply(points_W.T).T.astype(np.float32), X_WC=X_WC, capture_id=capture_id,
                 reason="")


def test_the_planner_refuses_a_plan_through_what_the_camera_saw_and_says_where(planner):
    query = CloudClearance(X_WR, CFG)
    clear = run_request(planner, query, PlanRequest(1, "clip", Q_HOME, "cystic_duct", 1, TARGET,
                                                    cloud=_cloud(np.array([[0.9, 0.2, 0.0]]))))
    assert clear.plan.ok, clear.plan.reason
    assert clear.plan.verification["clearance_source"] == "cloud"
    a, b = _rod_across_the_approach()
    refused = run_request(planner, query, PlanRequest(2, "clip", Q_HOME, "cystic_duct", 1, TARGET,
                                                      cloud=_cloud(_rod_points(a, b), capture_id=1)))
    plan = refused.plan
    assert not plan.ok and plan.reason.startswith("collision: shaft clearance") and "from the cloud" in plan.reason
    assert "mm behind the tip" in plan.reason and "in W" in plan.reason
    # Without a capture there is nothing to verify against: refused too.
    none = run_request(planner, query, PlanRequest(3, "clip", Q_HOME, "cystic_duct", 1, TARGET, cloud=None))
    assert not none.plan.ok and "no capture" in none.plan.reason


def test_the_preview_and_the_report_carry_the_clearance(planner):
    query = CloudClearance(X_WR, CFG, check=lambda q: 0.0042)
    res = run_request(planner, query, PlanRequest(1, "clip", Q_HOME, "cystic_duct", 1, TARGET,
                                                  cloud=_cloud(np.array([[0.62, 0.02, 0.03]]))))
    v = res.plan.verification
    assert res.plan.ok and v["check_clearance_m"] == pytest.approx(0.0042)
    text = clearance_text(v)
    assert text.startswith("min shaft clearance") and "behind the tip" in text and "phantom meshes: 4.2 mm" in text
    events = [GateEvent(t=1.0, type="plan", plan_id="a", clearance_m=0.006, check_clearance_m=0.0065),
              GateEvent(t=2.0, type="plan_retract", plan_id="b", clearance_m=0.009, check_clearance_m=0.0095),
              GateEvent(t=3.0, type="plan", plan_id="c", clearance_m=0.001)]
    figures = plan_clearances_mm(events, ("a", "b"))
    assert figures == pytest.approx({"clearance_mm": 6.0, "truth_clearance_mm": 6.5})
    summary = clearance_summary([figures, {"clearance_mm": None, "truth_clearance_mm": None}])
    assert summary["clearance_disagreement_mm"] == pytest.approx(0.5)


def test_a_new_capture_makes_a_new_occupancy_and_the_tool_is_not_an_obstacle():
    query = CloudClearance(X_WR, CFG)
    X_WT_home = query.tip_pose(Q_HOME)
    a, b = query.tool_axis(X_WT_home)
    tool = _rod_points(a, b, radius=SHAFT_RADIUS_M)          # the camera sees the tool where it stands
    occ = query.occupancy(_cloud(tool), Q_HOME, None)
    assert len(occ.points_W) == 0
    first = query.for_request(PlanRequest(1, "clip", Q_HOME, "cystic_duct", 0, TARGET, cloud=_cloud(tool, 0)))
    again = query.for_request(PlanRequest(2, "clip", Q_HOME, "cystic_duct", 0, TARGET, cloud=_cloud(tool, 0)))
    fresh = query.for_request(PlanRequest(3, "clip", Q_HOME, "cystic_duct", 0, TARGET,
                                          cloud=_cloud(np.array([[0.6, 0.0, 0.1]]), 1)))
    assert first.occupancy is again.occupancy and fresh.occupancy is not first.occupancy
    assert len(fresh.occupancy.points_W) == int(round(CFG.behind_m / CFG.behind_step_m)) + 1


def test_occupancy_points_drop_the_vessel_between_the_jaws_only():
    p = TARGET.translation()
    y = TARGET.rotation().matrix()[:, 1]
    pts = np.array([p, p + 0.002 * y, p + 0.02 * y])
    cloud = _cloud(pts)
    kept = occupancy_points(cloud.points, cloud.X_WC, TARGET, None, CloudClearanceConfig(behind_m=0.0))
    np.testing.assert_allclose(kept, pts[2:], atol=1e-6)


def test_the_switch_names_the_check():
    cfg = PlannerConfig()
    assert cfg.clearance == "cloud" and isinstance(scene_query_for(cfg, X_WR, hardware=True), CloudClearance)
    assert scene_query_for(PlannerConfig(clearance="none"), X_WR) is None
    with pytest.raises(ValueError, match="needs the simulated station"):
        scene_query_for(PlannerConfig(clearance="truth"), X_WR, hardware=True)
    with pytest.raises(ValueError, match="clearance must be one of"):
        PlannerConfig(clearance="mesh").validate()
    with pytest.raises(ValueError, match="cloud.behind_step_m"):
        PlannerConfig(cloud=CloudClearanceConfig(behind_step_m=0.0)).validate()
    with pytest.raises(TypeError, match="for_request"):
        CloudClearance(X_WR).plan_clearance(np.zeros((1, 7)), np.eye(3)[None], np.zeros((1, 3)))


def test_a_plans_clearance_check_is_fast(planner):
    """Time of the cloud check of one verified plan (every clearance_every-th sample) on a capture-sized cloud."""
    rng = np.random.default_rng(0)
    surface = np.c_[rng.uniform(0.45, 0.75, 15000), rng.uniform(-0.15, 0.15, 15000), rng.uniform(0.0, 0.03, 15000)]
    query = CloudClearance(X_WR, CFG)
    request = PlanRequest(1, "clip", Q_HOME, "cystic_duct", 1, TARGET, cloud=_cloud(surface))
    capture = query.for_request(request)
    plan = run_request(planner, query, request).plan
    idx = np.arange(0, len(plan.t_s), planner.config.clearance_every)
    Q, R, p = plan.q[idx], plan.R_WT[idx], plan.p_WT[idx]
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        capture.plan_clearance(Q, R, p)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.05, f"{np.median(times) * 1e3:.1f} ms per plan"


def test_the_two_pass_query_is_exact_over_the_samples():
    rng = np.random.default_rng(3)
    p_WR = np.array([0.64, 0.0, 0.24])
    points = np.c_[rng.uniform(0.5, 0.7, 3000), rng.uniform(-0.1, 0.1, 3000), rng.uniform(0.0, 0.06, 3000)]
    occ = Occupancy(points, p_WR, CFG)
    for _ in range(5):
        tips = np.c_[rng.uniform(0.55, 0.65, 7), rng.uniform(-0.05, 0.05, 7), rng.uniform(0.03, 0.12, 7)]
        R = []
        for p in tips:
            z = (p - p_WR) / np.linalg.norm(p - p_WR)
            x = np.cross([0.0, 1.0, 0.0], z)
            x /= np.linalg.norm(x)
            R.append(np.column_stack((x, np.cross(z, x), z)))
        R = np.array(R)
        pts, checked, _ = shaft_samples(R, tips, p_WR, CFG)
        brute = np.min(np.linalg.norm(pts[checked][:, None, :] - points[None], axis=2))
        found = occ.shaft_clearance(R, tips)
        assert found.clearance_m == pytest.approx(min(brute, CFG.max_distance_m) - SHAFT_RADIUS_M - CFG.noise_margin_m)


def test_the_gate_sends_the_capture_of_the_localization_and_logs_the_clearance():
    from lapclip.systems.operator import gate_core as core
    from lapclip.systems.operator.operators import Decision
    from lapclip.systems.types import ClipRecord, ClipTarget, Localization, Plan

    target = ClipTarget(vessel="cystic_duct", index=0, fraction=0.35, p_W=TARGET.translation(), X_WT=TARGET,
                        found=True)
    loc = Localization(targets=[target], capture_id=4)

    class Approve:
        def review_target(self, target, loc):
            return Decision("approve")

        def review_plan(self, plan):
            return None

    state = core.GateState(mode=core.REVIEW_TARGET, clip=("cystic_duct", 0), records=(ClipRecord("cystic_duct", 0),),
                           target=target, capture_request=5, awaiting_capture=5)
    for cloud, expected in ((_cloud(np.zeros((1, 3)), 4), True), (_cloud(np.zeros((1, 3)), 3), False), (None, False)):
        _, out = core.step(state, core.GateInputs(t=1.0, q=Q_HOME, v=np.zeros(7), localization=loc, cloud=cloud),
                           Approve())
        assert (out.plan_request.cloud is cloud) if expected else out.plan_request.cloud is None
    plan = Plan(plan_id="p", vessel="cystic_duct", index=0, X_WT_target=TARGET, t_s=np.zeros(1), q=np.zeros((1, 7)),
                p_WT=np.zeros((1, 3)), R_WT=np.eye(3)[None], phase=np.array(["insert"]), t_insert_end_s=0.0,
                duration_s=0.0, ok=True, reason="",
                verification={"min_clearance_m": 0.0031, "check_clearance_m": 0.004})
    s, _ = core.step(state, core.GateInputs(t=1.0, q=Q_HOME, v=np.zeros(7), localization=loc), Approve())
    s, out = core.step(s, core.GateInputs(t=1.1, q=Q_HOME, v=np.zeros(7), localization=loc,
                                          plan_result=core.PlanResult(s.pending.request_id, plan=plan)), Approve())
    event = next(e for e in out.events if e.type == "plan")
    assert event.to_dict()["clearance_m"] == 0.0031 and event.check_clearance_m == 0.004


def test_the_log_carries_the_clearance_each_plan_was_verified_with(planner, tmp_path):
    from lapclip.systems.logger.mcap_log import McapLog
    from lapclip.systems.logger.reader import iter_log

    query = CloudClearance(X_WR, CFG, check=lambda q: 0.005)
    plan = run_request(planner, query, PlanRequest(1, "clip", Q_HOME, "cystic_duct", 1, TARGET,
                                                   cloud=_cloud(np.array([[0.62, 0.02, 0.03]])))).plan
    with McapLog(tmp_path / "log.mcap") as log:
        log.log_plan(1.0, plan)
        log.log_event(1.0, GateEvent(t=1.0, type="plan", plan_id=plan.plan_id,
                                     clearance_m=plan.verification["min_clearance_m"],
                                     check_clearance_m=plan.verification["check_clearance_m"]).to_dict())
    got = {m.topic: m.value for m in iter_log(tmp_path / "log.mcap", topics=["/plan", "/operator/events"])}
    v = got["/plan"]["verification"]
    assert v["min_clearance_m"] == pytest.approx(plan.verification["min_clearance_m"])
    assert v["clearance_source"] == "cloud"
    assert len(v["min_clearance_p_W"]) == 3 and v["check_clearance_m"] == pytest.approx(0.005)
    assert got["/operator/events"]["clearance_m"] == pytest.approx(v["min_clearance_m"])
