"""The hardware station: the real Panda through drake-franka-driver's LCM contract, same ports as sim.

``MakeHardwareStation(scenario, lcm=None)`` builds a Diagram exporting the station contract
(architecture.md): input ``panda.position``; outputs ``panda.position_measured``,
``panda.velocity_estimated``, ``panda.state_estimated``, ``panda.torque_external``,
``camera.point_cloud``, ``camera.X_WC``; plus ``panda.status`` (a str: why commands are held).

- PANDA_STATUS (lcmt_panda_status) is decoded by ``PandaStatusDecoder``; a status older than
  ``hardware.status_timeout_s`` (wall clock, since its arrival) is stale.
- ``CommandGuard`` turns the controller's joint position command into lcmt_panda_command
  (position mode) stamped with WALL-CLOCK utime (drake-franka-driver drops commands more than
  --expire_sec from its clock; simulation time would be rejected). Before a command leaves, it checks
  the Panda's limits (panda-limits.md, with margin): positions inside the joint range, the step from the
  last sent command within v_max * dt and the change of that step within a_max * dt^2. A violating
  command is clamped to the limits and reported. Without a fresh status nothing new is sent: the last
  command is repeated (position mode holds it) and the status says why. The first command equals the
  measured position.
- The camera: ``hardware.camera: zivid`` captures with a Zivid camera on request (``ZividCamera``, the
  optional ``zivid`` package); ``folder`` (the default): ``NewestCloudFile`` serves the newest PLY/PCD file in
  ``hardware.cloud_dir`` (e.g. where the Zivid tool exports captures), in the camera frame, metres; the
  camera pose comes from the scenario (a calibrated X_WC). A sample .npz of ``lapclip generate`` is
  served too: a stand-in capture for runs against a robot simulator (franka-sim).

Tests run it in one process on ``memq://`` with a fake driver (tests/test_hardware_station.py): no
network traffic.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.lcm import DrakeLcm
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem
from pydrake.systems.primitives import ConstantValueSource

from lapclip.models.robot import PandaLimits

CONTROL_MODE_POSITION = 1  # drake-franka-driver's kPosition bit
LIMIT_MARGIN = 0.95        # command limits as a fraction of the published table


def wall_utime() -> int:
    return int(time.time() * 1e6)


class PandaStatusDecoder(LeafSystem):
    """lcmt_panda_status -> the station's state ports, with a staleness check on wall-clock age.

    .. pydrake_system::

        name: PandaStatusDecoder
        input_ports:
        - lcmt_panda_status
        output_ports:
        - panda.position_measured
        - panda.velocity_estimated
        - panda.state_estimated
        - panda.torque_external
        - fresh
    """

    def __init__(self, timeout_s: float, period_s: float = 0.001, clock=time.monotonic):
        super().__init__()
        from drake import lcmt_panda_status

        self._timeout = float(timeout_s)
        self._clock = clock
        self._status_port = self.DeclareAbstractInputPort("lcmt_panda_status",
                                                          Value[object](lcmt_panda_status()))
        # State: the last valid status and the wall-clock (monotonic) time it arrived.
        self._index = self.DeclareAbstractState(Value[object]((None, None)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        self.DeclareVectorOutputPort("panda.position_measured", 7, lambda c, o: o.SetFromVector(self._get(c, "q")))
        self.DeclareVectorOutputPort("panda.velocity_estimated", 7, lambda c, o: o.SetFromVector(self._get(c, "v")))
        self.DeclareVectorOutputPort("panda.state_estimated", 14, lambda c, o: o.SetFromVector(
            np.concatenate([self._get(c, "q"), self._get(c, "v")])))
        self.DeclareVectorOutputPort("panda.torque_external", 7, lambda c, o: o.SetFromVector(self._get(c, "tau")))
        self.DeclareAbstractOutputPort("fresh", lambda: AbstractValue.Make(""), self._calc_fresh)

    def _update(self, context, state):
        msg = self._status_port.Eval(context)
        last, _ = context.get_abstract_state(self._index).get_value()
        if msg.num_joints == 7 and (last is None or msg.utime != last.utime):
            state.get_mutable_abstract_state(self._index).set_value((msg, self._clock()))

    def _get(self, context, what: str) -> np.ndarray:
        msg, _ = context.get_abstract_state(self._index).get_value()
        if msg is None:
            return np.full(7, np.nan)
        field = {"q": msg.joint_position, "v": msg.joint_velocity, "tau": msg.joint_torque_external}[what]
        return np.asarray(field, float)

    def _calc_fresh(self, context, output):
        """Empty when the status is fresh, else the reason (e.g. "no status yet")."""
        msg, arrival = context.get_abstract_state(self._index).get_value()
        if msg is None:
            output.set_value("no PANDA_STATUS received yet")
        elif self._clock() - arrival > self._timeout:
            output.set_value(f"PANDA_STATUS stale for {self._clock() - arrival:.2f} s")
        elif msg.robot_mode == msg.kReflex:
            output.set_value("robot in reflex mode")
        else:
            output.set_value("")


class CommandGuard(LeafSystem):
    """The last check before a command leaves: limits, freshness, wall-clock stamp (module docstring).

    .. pydrake_system::

        name: CommandGuard
        input_ports:
        - panda.position
        - panda.position_measured
        - fresh
        output_ports:
        - lcmt_panda_command
        - status
    """

    def __init__(self, dt: float = 0.001, limits: PandaLimits | None = None):
        super().__init__()
        from drake import lcmt_panda_command

        self._cmd_type = lcmt_panda_command
        lim = limits or PandaLimits()
        # Shrink each joint range about its middle (joints 4 and 6 are not symmetric about 0).
        mid = 0.5 * (lim.q_min + lim.q_max)
        half = 0.5 * (lim.q_max - lim.q_min) * LIMIT_MARGIN
        self._q_lo, self._q_hi = mid - half, mid + half
        self._dq_max = lim.v_max * LIMIT_MARGIN * dt
        self._ddq_max = lim.a_max * LIMIT_MARGIN * dt * dt
        self._cmd_port = self.DeclareVectorInputPort("panda.position", 7)
        self._meas_port = self.DeclareVectorInputPort("panda.position_measured", 7)
        self._fresh_port = self.DeclareAbstractInputPort("fresh", AbstractValue.Make(""))
        self._index = self.DeclareAbstractState(Value[object]({"last": None, "step": np.zeros(7), "why": "idle"}))
        self.DeclarePeriodicUnrestrictedUpdateEvent(dt, 0.0, self._update)
        self.DeclareAbstractOutputPort("lcmt_panda_command", lambda: Value[object](lcmt_panda_command()),
                                       self._calc_command)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(""), self._calc_status)

    def guard(self, last, step, q_cmd, q_meas, fresh: str):
        """Pure logic: (q to send or None, step, reason). Exposed for tests."""
        if fresh:
            return last, np.zeros(7), f"holding: {fresh}"
        if last is None:  # the first command equals the measured position
            if not np.all(np.isfinite(q_meas)):
                return None, np.zeros(7), "holding: no valid measured position"
            return np.asarray(q_meas, float).copy(), np.zeros(7), "latched the measured position"
        q_cmd = np.asarray(q_cmd, float)
        if not np.all(np.isfinite(q_cmd)):
            return last, np.zeros(7), "holding: the controller sent a non-finite command"
        why = []
        target = np.clip(q_cmd, self._q_lo, self._q_hi)
        if np.any(target != q_cmd):
            why.append("position limit")
        d = target - last
        d_lim = np.clip(d, np.maximum(-self._dq_max, step - self._ddq_max), np.minimum(self._dq_max, step + self._ddq_max))
        if np.any(np.abs(d_lim - d) > 1e-12):
            why.append("velocity/acceleration limit")
        q = last + d_lim
        return q, d_lim, ("clamped: " + ", ".join(why)) if why else "ok"

    def _update(self, context, state):
        mem = context.get_abstract_state(self._index).get_value()
        q, step, why = self.guard(mem["last"], mem["step"], self._cmd_port.Eval(context),
                                  self._meas_port.Eval(context), self._fresh_port.Eval(context))
        state.get_mutable_abstract_state(self._index).set_value({"last": q, "step": step, "why": why})

    def _calc_command(self, context, output):
        q = context.get_abstract_state(self._index).get_value()["last"]
        msg = self._cmd_type()
        msg.utime = wall_utime()
        msg.control_mode_expected = CONTROL_MODE_POSITION
        if q is not None:
            msg.num_joint_position = 7
            msg.joint_position = [float(v) for v in q]
        output.set_value(msg)

    def _calc_status(self, context, output):
        output.set_value(context.get_abstract_state(self._index).get_value()["why"])


class NewestCloudFile(LeafSystem):
    """Serves the newest PLY/PCD file of a folder as a PointCloud in the camera frame (metres).

    .. pydrake_system::

        name: NewestCloudFile
        output_ports:
        - point_cloud
    """

    def __init__(self, folder: str | Path):
        super().__init__()
        self._folder = Path(folder) if folder else None
        self.DeclareAbstractOutputPort("point_cloud", lambda: AbstractValue.Make(PointCloud(0)), self._calc)

    def _calc(self, context, output):
        from lapclip.systems.pointcloud.source import read_cloud_file

        files = [] if self._folder is None or not self._folder.is_dir() else sorted(
            (p for p in self._folder.iterdir() if p.suffix.lower() in (".ply", ".pcd", ".npz")),
            key=lambda p: p.stat().st_mtime)
        points = np.zeros((0, 3))
        if files:
            try:
                points, _, _ = read_cloud_file(files[-1])
            except ValueError:
                points = np.zeros((0, 3))  # the source reports an empty capture; nothing crashes
        cloud = PointCloud(len(points), Fields(BaseField.kXYZs))
        cloud.mutable_xyzs()[:] = np.asarray(points, np.float32).T
        output.set_value(cloud)


class ZividCamera(LeafSystem):
    """Captures with a Zivid camera (the ``zivid`` package over the Zivid SDK) whenever its output is
    evaluated at a new time, i.e. when the point-cloud source asks for a capture; serves the cloud in
    the camera frame, metres, without the points the camera could not measure (NaN).

    .. pydrake_system::

        name: ZividCamera
        output_ports:
        - point_cloud

    ``settings``: a Zivid settings .yml (Zivid Studio exports them); empty: one default acquisition.
    ``serial``: which camera; empty: the first one found.

    Raises:
        RuntimeError (one line) when the zivid package or the camera is missing.
    """

    def __init__(self, settings: str = "", serial: str = "", *, zivid_module=None):
        super().__init__()
        if zivid_module is None:
            try:
                import zivid as zivid_module  # noqa: PLC0415 - optional extra
            except ImportError:
                raise RuntimeError("hardware.camera 'zivid' needs the zivid package and the Zivid SDK: install the "
                                   "SDK from zivid.com, then pip install zivid (or use camera: folder)") from None
        self._zivid = zivid_module
        try:
            self._app = zivid_module.Application()
            self._camera = (self._app.connect_camera(serial_number=serial) if serial
                            else self._app.connect_camera())
        except Exception as e:  # noqa: BLE001 - the SDK's own exception types
            raise RuntimeError(f"no Zivid camera{' ' + serial if serial else ''} could be connected: "
                               f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        if settings:
            if not Path(settings).is_file():
                raise RuntimeError(f"Zivid settings file {settings}: no such file")
            self._settings = zivid_module.Settings.load(settings)
        else:
            self._settings = zivid_module.Settings(acquisitions=[zivid_module.Settings.Acquisition()])
        self._last = (None, PointCloud(0))
        self.DeclareAbstractOutputPort("point_cloud", lambda: AbstractValue.Make(PointCloud(0)), self._calc)

    @staticmethod
    def to_points_m(xyz_mm) -> np.ndarray:
        """(H, W, 3) or (N, 3) millimetres with NaN for missing -> (M, 3) metres, finite only."""
        pts = np.asarray(xyz_mm, np.float64).reshape(-1, 3)
        return pts[np.all(np.isfinite(pts), axis=1)] * 1e-3

    def _calc(self, context, output):
        t = context.get_time()
        if self._last[0] != t:
            frame = self._camera.capture(self._settings)
            points = self.to_points_m(frame.point_cloud().copy_data("xyz"))
            cloud = PointCloud(len(points), Fields(BaseField.kXYZs))
            cloud.mutable_xyzs()[:] = points.T.astype(np.float32)
            self._last = (t, cloud)
        output.set_value(self._last[1])


def MakeHardwareStation(scenario, *, lcm=None):
    """The hardware station Diagram (module docstring). ``lcm``: a DrakeLcm (default from the scenario)."""
    from drake import lcmt_panda_command, lcmt_panda_status

    from lapclip.systems.pointcloud.camera import camera_pose

    hw = scenario.hardware
    builder = DiagramBuilder()
    lcm = lcm or DrakeLcm(hw.lcm_url)
    builder.AddNamedSystem("lcm", LcmInterfaceSystem(lcm))
    sub = builder.AddNamedSystem("panda.status_subscriber", LcmSubscriberSystem.Make(
        hw.status_channel, lcmt_panda_status, lcm))
    decoder = builder.AddNamedSystem("panda.status_decoder", PandaStatusDecoder(hw.status_timeout_s,
                                                                                 scenario.time_step))
    builder.Connect(sub.get_output_port(), decoder.GetInputPort("lcmt_panda_status"))
    guard = builder.AddNamedSystem("panda.command_guard", CommandGuard(scenario.time_step))
    builder.Connect(decoder.GetOutputPort("panda.position_measured"), guard.GetInputPort("panda.position_measured"))
    builder.Connect(decoder.GetOutputPort("fresh"), guard.GetInputPort("fresh"))
    pub = builder.AddNamedSystem("panda.command_publisher", LcmPublisherSystem.Make(
        hw.command_channel, lcmt_panda_command, lcm, publish_period=scenario.time_step))
    builder.Connect(guard.GetOutputPort("lcmt_panda_command"), pub.get_input_port())
    builder.ExportInput(guard.GetInputPort("panda.position"), "panda.position")
    for name in ("panda.position_measured", "panda.velocity_estimated", "panda.state_estimated",
                 "panda.torque_external"):
        builder.ExportOutput(decoder.GetOutputPort(name), name)
    if hw.camera == "zivid":
        camera = builder.AddNamedSystem("camera.zivid", ZividCamera(hw.zivid_settings, hw.zivid_serial))
    elif hw.camera == "folder":
        camera = builder.AddNamedSystem("camera.files", NewestCloudFile(hw.cloud_dir))
    else:
        raise ValueError(f"hardware.camera must be 'folder' or 'zivid', got {hw.camera!r}")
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
