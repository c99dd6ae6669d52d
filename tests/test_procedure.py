"""The whole procedure: a shortened end-to-end run (one clip), its outputs, and clip evaluation."""

import json
import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.diagrams.procedure import evaluate_clip
from lapclip.diagrams.scenario import LoadScenario

REPORT_KEYS = {"clips", "success_count", "clip_count", "wall_s", "sim_s", "phantom_seed"}
CLIP_KEYS = {"vessel", "index", "success", "lateral_error_mm", "angle_error_deg", "rcm_max_error_mm",
             "reacquisitions"}


def _X_WT(p, yaw_deg=0.0):
    # T y along world x (the vessel below), T z down (shaft), T x = y cross z.
    R = np.column_stack([[0, 1, 0], [1, 0, 0], [0, 0, -1]]) @ RotationMatrix.MakeZRotation(
        math.radians(yaw_deg)).matrix()
    return RigidTransform(RotationMatrix(R), p)


def test_evaluate_clip_hand_computed_cases():
    line = np.c_[np.linspace(-0.05, 0.05, 11), np.zeros(11), np.zeros(11)]  # vessel along world x
    ok = evaluate_clip(_X_WT([0.0, 0.0003, 0.0]), line)
    assert ok["success"] and ok["lateral_error_m"] == pytest.approx(0.0003)
    assert ok["angle_error_deg"] == pytest.approx(0.0, abs=1e-9)
    off = evaluate_clip(_X_WT([0.0, 0.001, 0.0]), line)
    assert not off["success"] and "lateral" in off["reason"]
    turned = evaluate_clip(_X_WT([0.0, 0.0, 0.0], yaw_deg=25.0), line)
    assert turned["angle_error_deg"] == pytest.approx(25.0, abs=1e-6) and not turned["success"]
    high = evaluate_clip(_X_WT([0.0, 0.0, 0.02]), line)  # vessel 20 mm beyond the jaws
    assert not high["success"] and "outside the jaws" in high["reason"]


@pytest.fixture(scope="module")
def one_clip_run(tmp_path_factory):
    from lapclip.diagrams.procedure import RunProcedure

    out = tmp_path_factory.mktemp("one_clip")
    scenario = LoadScenario(scenario_name="OneClip", data="{segmenter: {use_ground_truth: true}}")
    report = RunProcedure(scenario, out_dir=out, quiet=True)
    return out, report


def test_one_clip_end_to_end(one_clip_run):
    out, report = one_clip_run
    assert REPORT_KEYS <= set(report)
    assert report["clip_count"] == 1
    clip = report["clips"][0]
    assert CLIP_KEYS <= set(clip)
    assert clip["success"], clip
    assert clip["lateral_error_mm"] < 0.75 and clip["angle_error_deg"] < 20
    assert clip["tracking_error_mm"] < 0.3  # tip within 0.3 mm of the planned target at closing
    assert json.loads((out / "report.json").read_text()) == json.loads(json.dumps(report))
    html = (out / "replay.html").read_text()
    assert "<html" in html.lower() and len(html) > 10000


def test_no_motion_without_approval_over_the_whole_log(one_clip_run):
    from lapclip.systems.logger.mcap_log import iter_log

    out, _ = one_clip_run
    approved, commanded_plans, events = set(), [], []
    for msg in iter_log(out / "log.mcap", topics=["/operator/events", "/plan"]):
        if msg.topic == "/operator/events":
            events.append(msg.value)
            if msg.value.get("type") == "approve":
                approved.add((msg.value["plan_id"], msg.log_time_ns))
        elif msg.topic == "/plan" and msg.value:
            commanded_plans.append((msg.value.get("plan_id"), msg.log_time_ns))
    assert any(e.get("type") == "close" for e in events)
    assert commanded_plans, "the log holds the plans that reached the controller"
    for plan_id, t in commanded_plans:
        assert any(pid == plan_id and t_ok <= t for pid, t_ok in approved), plan_id


def test_the_log_is_readable_with_foxglove_schemas(one_clip_run):
    from mcap.reader import make_reader

    out, _ = one_clip_run
    with open(out / "log.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name for s in summary.schemas.values()}
    assert {"foxglove.PointCloud", "foxglove.SceneUpdate", "foxglove.FrameTransform"} <= schemas
    topics = {c.topic for c in summary.channels.values()}
    assert {"/camera/points", "/tf", "/operator/events", "/scenario"} <= topics


def test_an_interrupt_a_callback_swallowed_still_ends_the_run_at_the_next_step(tmp_path):
    """A signal's KeyboardInterrupt raised inside a compiled callback (drake's log sink) is printed and lost;
    the signal's record (``interrupted``) still ends the run within a step, with its report."""
    from lapclip.diagrams.procedure import RunProcedure

    scenario = LoadScenario(scenario_name="OneClip", data="{segmenter: {use_ground_truth: true}, "
                                                          "logging: {log_clouds: false}}")
    calls = []

    def interrupted():  # the signal "came" at the 50th look, well inside the first second of sim time
        calls.append(1)
        return len(calls) >= 50

    report = RunProcedure(scenario, out_dir=tmp_path, quiet=True, interrupted=interrupted)
    assert report["status"] == "interrupted"
    assert len(calls) == 50 and report["sim_s"] < 1.0
    assert json.loads((tmp_path / "report.json").read_text())["status"] == "interrupted"
