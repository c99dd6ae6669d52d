"""The hardware station: the real Panda through drake-franka-driver's LCM contract, same ports as sim.

``MakeHardwareStation(scenario, lcm=None)`` builds a Diagram exporting the station contract
(docs/architecture.md): input ``panda.position``; outputs ``panda.position_measured``,
``panda.velocity_estimated``, ``panda.state_estimated``, ``panda.torque_external``,
``camera.point_cloud``, ``camera.X_WC``; plus ``panda.status`` (a str: why commands are held).

- The LCM side follows ``scenario.hardware.contract`` (``LcmContract``, systems/hardware/contract.py, the
  contract the robot-side driver keeps too: channels, control mode, status timeout, command period) on the
  bus ``scenario.lcm_buses[scenario.hardware.lcm_bus]`` (Drake's DrakeLcmParams).
- PANDA_STATUS is decoded by ``PandaStatusDecoder`` and the controller's command leaves through
  ``CommandGuard`` (both in systems/hardware/panda_lcm.py: staleness, wall-clock stamps, the Panda's
  limits checked before a command leaves, hold without a fresh status), one command per
  ``contract.command_period_s``, published by ``CommandPublisher`` with its tag when the contract names a
  key (``contract.key_file``; required when the bus can leave the host: systems/hardware/command_auth.py).
- The camera: ``hardware.camera: zivid`` captures with a Zivid camera on request (``ZividCamera``, the
  optional ``zivid`` package; systems/hardware/cameras.py); ``folder`` (the default): ``NewestCloudFile``
  serves the newest PLY/PCD file in
  ``hardware.cloud_dir`` (e.g. where the Zivid tool exports captures), in the camera frame, metres; the
  camera pose comes from the scenario (a calibrated X_WC). A sample .npz of ``lapclip generate`` is
  served too: a stand-in capture for runs against a robot simulator (franka-sim).

Tests run it in one process on ``memq://`` with a fake driver (tests/test_hardware_station.py): no
network traffic.
"""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.lcm import LcmInterfaceSystem, LcmSubscriberSystem
from pydrake.systems.primitives import ConstantValueSource

from lapclip.systems.hardware.cameras import NewestCloudFile, ZividCamera
from lapclip.systems.hardware.command_auth import key_or_refusal
from lapclip.systems.hardware.panda_lcm import CommandGuard, CommandPublisher, PandaStatusDecoder


def MakeHardwareStation(scenario, *, lcm=None):
    """The hardware station Diagram (module docstring). ``lcm``: a DrakeLcm (default: one on the scenario's
    ``lcm_buses[hardware.lcm_bus]``)."""
    from drake import lcmt_panda_status

    from lapclip.systems.pointcloud.camera import camera_pose

    hw = scenario.hardware
    try:
        hw.validate()
    except ValueError as e:
        raise ValueError(f"hardware.{e}") from None
    contract = hw.contract
    builder = DiagramBuilder()
    lcm = lcm or DrakeLcm(scenario.lcm_buses[hw.lcm_bus])
    # A bus that can leave this host carries only tagged commands (the key both ends share).
    key = key_or_refusal(lcm.get_lcm_url(), contract.key_file, "hardware.contract.key_file")
    builder.AddNamedSystem("lcm", LcmInterfaceSystem(lcm))
    sub = builder.AddNamedSystem("panda.status_subscriber", LcmSubscriberSystem.Make(
        contract.status_channel, lcmt_panda_status, lcm))
    decoder = builder.AddNamedSystem("panda.status_decoder", PandaStatusDecoder(
        contract.status_timeout_s, contract.command_period_s))
    builder.Connect(sub.get_output_port(), decoder.GetInputPort("lcmt_panda_status"))
    guard = builder.AddNamedSystem("panda.command_guard", CommandGuard(
        contract.command_period_s, control_mode=contract.control_mode_bit))
    builder.Connect(decoder.GetOutputPort("panda.position_measured"), guard.GetInputPort("panda.position_measured"))
    builder.Connect(decoder.GetOutputPort("fresh"), guard.GetInputPort("fresh"))
    pub = builder.AddNamedSystem("panda.command_publisher", CommandPublisher(
        lcm, contract.command_channel, contract.command_period_s, key))
    builder.Connect(guard.GetOutputPort("lcmt_panda_command"), pub.get_input_port())
    builder.ExportInput(guard.GetInputPort("panda.position"), "panda.position")
    for name in ("panda.position_measured", "panda.velocity_estimated", "panda.state_estimated",
                 "panda.torque_external"):
        builder.ExportOutput(decoder.GetOutputPort(name), name)
    if hw.camera == "zivid":
        camera = builder.AddNamedSystem("camera.zivid", ZividCamera(hw.zivid_settings, hw.zivid_serial))
    else:  # "folder" (HardwareConfig.validate allows no other)
        camera = builder.AddNamedSystem("camera.files", NewestCloudFile(hw.cloud_dir))
    builder.ExportOutput(camera.get_output_port(), "camera.point_cloud")
    err = scenario.camera.calibration_error
    if any(err.position_m) or any(err.rpy_deg):
        raise ValueError("camera.calibration_error is a simulation setting; on the real bench the calibration "
                         "(lapclip calibrate) has its own error: remove the field")
    pose = builder.AddNamedSystem("camera.pose", ConstantValueSource(AbstractValue.Make(camera_pose(scenario.camera))))
    builder.ExportOutput(pose.get_output_port(), "camera.X_WC")
    builder.ExportOutput(guard.GetOutputPort("status"), "panda.status")
    diagram = builder.Build()
    diagram.set_name("hardware_station")
    return diagram
