"""McapLogger: fixed inputs in a short Simulator run; on-change logging; optional ports; /tf from a plant."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from pydrake.common.yaml import yaml_load_typed
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator

from lapclip.systems.logger.config import LoggingConfig
from lapclip.systems.logger.fixtures import fake_localize, fake_segment, make_cloud, make_plan
from lapclip.systems.logger.mcap_log import iter_log
from lapclip.systems.logger.system import McapLogger


def _fix_all(logger, context, capture_id=0, events=None, plan_id="plan-0"):
    cloud = make_cloud(capture_id)
    seg = fake_segment(cloud.points, capture_id)
    logger.GetInputPort("cloud").FixValue(context, cloud)
    logger.GetInputPort("segmentation").FixValue(context, seg)
    logger.GetInputPort("localization").FixValue(context, fake_localize(seg))
    logger.GetInputPort("plan").FixValue(context, make_plan(plan_id))
    logger.GetInputPort("operator_events").FixValue(context, events or [{"kind": "approve", "plan_id": plan_id}])
    logger.GetInputPort("placed_clips").FixValue(context, [RigidTransform([0.6, 0, 0.04])])
    logger.GetInputPort("operator_gate_status").FixValue(context, "hold")
    logger.GetInputPort("rcm_controller_status").FixValue(context, {"phase": "hold"})
    logger.GetInputPort("panda.state_estimated").FixValue(context, np.r_[np.linspace(0, 0.6, 7), np.zeros(7)])
    logger.GetInputPort("panda.position").FixValue(context, np.linspace(0, 0.6, 7))


def test_simulator_run_logs_periodic_joints_and_changes_once(tmp_path):
    path = tmp_path / "log.mcap"
    config = LoggingConfig(joint_rate_hz=50.0, poll_rate_hz=20.0)
    logger = McapLogger(path, config, X_WR=RigidTransform([0.6, 0.0, 0.24]), scenario_yaml="a: 1\n")
    context = logger.CreateDefaultContext()
    _fix_all(logger, context)
    simulator = Simulator(logger, context)
    simulator.AdvanceTo(1.0)
    # New capture, one more event, same plan: exactly one more cloud/segmentation/localization/event.
    _fix_all(logger, context, capture_id=1,
             events=[{"kind": "approve", "plan_id": "plan-0"}, {"kind": "close", "plan_id": "plan-0"}])
    simulator.AdvanceTo(2.0)
    status = logger.GetOutputPort("status").Eval(context)
    assert status.startswith("logging to log.mcap") and int(status.split()[-2]) > 200
    logger.close()
    counts = Counter(m.topic for m in iter_log(path))
    assert counts["/panda/joint_states"] == 101 and counts["/panda/command"] == 101  # t = 0, 0.02, ..., 2.0
    assert counts["/camera/points"] == 2 and counts["/perception/segmentation"] == 2
    assert counts["/perception/localization"] == 2 and counts["/plan"] == 1
    assert counts["/operator/events"] == 2
    assert counts["/status/operator_gate"] == 1 and counts["/status/rcm_controller"] == 1
    assert counts["/scenario"] == 1
    events = [m for m in iter_log(path, topics=["/operator/events"])]
    assert [e.value["kind"] for e in events] == ["approve", "close"] and events[1].log_time_ns > 1_000_000_000
    tf = [(m.value.parent_frame_id, m.value.child_frame_id) for m in iter_log(path, topics=["/tf"])]
    assert tf.count(("world", "rcm")) == 1 and tf.count(("world", "camera")) == 2


def test_unconnected_ports_are_skipped_and_forced_publish_works(tmp_path):
    path = tmp_path / "log.mcap"
    logger = McapLogger(path, LoggingConfig(log_clouds=False))
    context = logger.CreateDefaultContext()
    logger.GetInputPort("cloud").FixValue(context, make_cloud(0))
    logger.GetInputPort("operator_gate_status").FixValue(context, "hold")
    logger.ForcedPublish(context)
    logger.ForcedPublish(context)  # nothing changed: nothing new
    logger.GetInputPort("operator_gate_status").FixValue(context, "approved plan-1")
    logger.ForcedPublish(context)
    logger.close()
    counts = Counter(m.topic for m in iter_log(path))
    assert counts == {"/tf": 1, "/status/operator_gate": 2}  # log_clouds=False: only the camera transform


def _chain_urdf(n=7):
    links = "".join(f'<link name="link{i}"><inertial><mass value="1"/>'
                    f'<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>'
                    for i in range(n + 1))
    joints = "".join(f'<joint name="j{i}" type="revolute"><parent link="link{i - 1}"/><child link="link{i}"/>'
                     f'<origin xyz="0 0 0.1"/><axis xyz="0 1 0"/><limit lower="-3" upper="3"/></joint>'
                     for i in range(1, n + 1))
    return f'<robot name="chain">{links}{joints}</robot>'


def test_tf_of_plant_frames(tmp_path):
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModelsFromString(_chain_urdf(), "urdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("link0"))
    plant.Finalize()
    path = tmp_path / "log.mcap"
    logger = McapLogger(path, plant=plant, tf_frames=["link7"])
    context = logger.CreateDefaultContext()
    q = np.full(7, 0.2)
    logger.GetInputPort("panda.state_estimated").FixValue(context, np.r_[q, np.zeros(7)])
    logger.ForcedPublish(context)
    logger.close()
    tf = [m.value for m in iter_log(path, topics=["/tf"])]
    assert [(m.parent_frame_id, m.child_frame_id) for m in tf] == [("world", "link7")]
    pc = plant.CreateDefaultContext()
    plant.SetPositions(pc, q)
    p = plant.GetFrameByName("link7").CalcPoseInWorld(pc).translation()
    np.testing.assert_allclose([tf[0].translation.x, tf[0].translation.y, tf[0].translation.z], p, atol=1e-9)
    assert np.linalg.norm(p[:2]) > 0.1  # the chain really bent


def test_bad_construction_is_refused(tmp_path):
    with pytest.raises(ValueError, match="rates must be positive"):
        McapLogger(tmp_path / "a.mcap", LoggingConfig(joint_rate_hz=0.0))
    with pytest.raises(ValueError, match="tf_frames need a plant"):
        McapLogger(tmp_path / "b.mcap", tf_frames=["tip"])


def test_config_loads_from_yaml():
    config = yaml_load_typed(schema=LoggingConfig, data="{joint_rate_hz: 25.0, log_clouds: false}",
                             defaults=LoggingConfig())
    assert config.joint_rate_hz == 25.0 and config.log_clouds is False and config.chunk_size_bytes == 262144


def test_status_ports_connect_to_string_and_dict_outputs(tmp_path):
    from pydrake.common.value import AbstractValue
    from pydrake.systems.framework import DiagramBuilder, LeafSystem

    class Stage(LeafSystem):
        def __init__(self, value):
            super().__init__()
            self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(value),
                                           lambda context, out: out.set_value(value))

    builder = DiagramBuilder()
    logger = builder.AddSystem(McapLogger(tmp_path / "log.mcap", status_stages={"a": "", "b": {}}))
    builder.Connect(builder.AddSystem(Stage("ready")).get_output_port(), logger.GetInputPort("a_status"))
    builder.Connect(builder.AddSystem(Stage({"phase": "hold"})).get_output_port(), logger.GetInputPort("b_status"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.1)
    logger.close()
    statuses = {m.topic: m.value for m in iter_log(tmp_path / "log.mcap")}
    assert statuses == {"/status/a": {"stage": "a", "status": "ready"}, "/status/b": {"stage": "b", "phase": "hold"}}


def test_placed_clips_accept_transforms_objects_and_dicts():
    from types import SimpleNamespace

    from lapclip.systems.logger.system import _clip_pose

    X = RigidTransform([0.6, 0.01, 0.04])
    for clip in (X, SimpleNamespace(X_WT=X), {"X_WT": X.GetAsMatrix4()}, {"X_WT": X}):
        np.testing.assert_allclose(_clip_pose(clip).GetAsMatrix4(), X.GetAsMatrix4())


def test_gate_events_and_controller_status_log_as_their_fields(tmp_path):
    """Typed values on the way back are logged as the dicts they replace: an event's own fields only (no
    nulls for the fields of other event types), the controller status with every key in order."""
    from lapclip.systems.types import ControllerStatus, GateEvent, PlacedClip

    path = tmp_path / "log.mcap"
    logger = McapLogger(path)
    context = logger.CreateDefaultContext()
    events = (GateEvent(t=0.5, type="capture", vessel="cystic_duct", index=0, capture_request=1),
              GateEvent(t=0.7, type="done", reason="all clips done", outcome="completed"))
    status = ControllerStatus(mode="executing", phase="insert", plan_id="clip-cystic_duct-0-1", progress=0.5,
                              rcm_error_m=1e-4)
    logger.GetInputPort("operator_events").FixValue(context, events)
    logger.GetInputPort("rcm_controller_status").FixValue(context, status)
    logger.GetInputPort("placed_clips").FixValue(
        context, (PlacedClip(vessel="cystic_duct", index=0, t_s=0.6, X_WT=RigidTransform([0.6, 0, 0.04])),))
    logger.ForcedPublish(context)
    logger.close()
    logged = [m.value for m in iter_log(path, topics=["/operator/events"])]
    assert logged == [{"t": 0.5, "type": "capture", "vessel": "cystic_duct", "index": 0, "capture_request": 1},
                      {"t": 0.7, "type": "done", "reason": "all clips done", "outcome": "completed"}]
    (st,) = [m.value for m in iter_log(path, topics=["/status/rcm_controller"])]
    assert list(st) == ["stage", "mode", "phase", "plan_id", "progress", "done", "done_plan_id", "holding",
                        "refused_plan_id", "rcm_error_m", "rcm_error_measured_m", "max_rcm_error_m",
                        "tracking_error_m", "tracking_error_rad", "solver", "reason"]
    assert st["phase"] == "insert" and st["rcm_error_m"] == 1e-4 and st["max_rcm_error_m"] is None
    assert Counter(m.topic for m in iter_log(path))["/perception/scene"] == 1      # the placed clip's cube
