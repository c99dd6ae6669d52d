"""McapLogger: the LeafSystem that taps every stage's output into an MCAP log (see mcap_log.py for channels)."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem

from lapclip.systems.logger.config import LoggingConfig
from lapclip.systems.logger.mcap_log import CAMERA_FRAME, TOPIC_COMMAND, WORLD_FRAME, McapLog, _jsonable
from lapclip.systems.types import ControllerStatus

log = logging.getLogger(__name__)

# The stages whose status is logged, named as the diagram names their systems (procedure.py), each with an
# example of its status value: the input port's type must match the output's ("" -> std::string; a
# types.ControllerStatus or a dict -> a Python object).
DEFAULT_STATUS_STAGES = {"point_cloud_source": "", "segmenter": "", "spline_localizer": "", "operator_gate": "",
                         "rcm_controller": ControllerStatus()}


def _clip_pose(clip) -> RigidTransform:
    """A placed clip as a RigidTransform X_WT, an object with ``X_WT``, or a dict with "X_WT" (4x4 or
    RigidTransform)."""
    X = clip["X_WT"] if isinstance(clip, dict) else getattr(clip, "X_WT", clip)
    if isinstance(X, RigidTransform):
        return X
    return RigidTransform(np.asarray(X, dtype=float).reshape(4, 4))


class McapLogger(LeafSystem):
    """Writes the diagram's signals to an MCAP file with Foxglove schemas.

    .. pydrake_system::

        name: McapLogger
        input_ports:
        - cloud
        - segmentation
        - localization
        - plan
        - operator_events
        - placed_clips
        - point_cloud_source_status
        - segmenter_status
        - spline_localizer_status
        - operator_gate_status
        - rcm_controller_status
        - panda.state_estimated
        - panda.position
        output_ports:
        - status

    Every input is optional: an unconnected port is skipped. Inputs:

    - ``cloud`` (types.Cloud, frame C): logged once per capture_id (if config.log_clouds), with the
      world -> camera transform X_WC on /tf.
    - ``segmentation`` (types.Segmentation): once per capture_id (predicted labels, if config.log_segmentations).
    - ``localization`` (types.Localization): once per capture_id (splines, targets).
    - ``plan`` (types.Plan or None): once per plan_id.
    - ``operator_events`` (sequence of types.GateEvent or dicts, append-only): each new entry once.
    - ``placed_clips`` (sequence of types.PlacedClip, RigidTransform X_WT, or objects / dicts with X_WT): when
      the count changes.
    - ``<stage>_status`` (str, types.ControllerStatus or dict) for each of ``status_stages``: on change, to
      /status/<stage>.
    - ``panda.state_estimated`` (14: q rad, v rad/s) and ``panda.position`` (7, commanded q rad): periodically
      at config.joint_rate_hz; with ``plant`` given, also the world poses of ``tf_frames`` on /tf.

    The event-like inputs are polled at config.poll_rate_hz. Writing is a side effect of publish events (like
    Drake's VideoWriter); what was already logged is remembered by the system object, not the Context, so
    use one logger per simulation. Call ``close()`` at the end (it writes the MCAP summary); a run that dies
    first still leaves a readable file (mcap_log.py). Output ``status`` (str): where it logs and how much.

    Args:
        log: an McapLog, or a path for a new one (then owned and closed by this system).
        config: LoggingConfig.
        plant: optional MultibodyPlant whose 7 positions are the Panda's (e.g. the controller's plant), for /tf.
        tf_frames: names of plant frames to put on /tf as world -> frame (e.g. "panda_link1" ... "tip").
        X_WR: the trocar/RCM pose, logged as world -> rcm.
        scenario_yaml: the resolved scenario, logged once at t = 0 on /scenario.
        status_stages: which ``<stage>_status`` ports to declare: names (string statuses), or a mapping from
            name to an example status value that sets the port's type ("" for std::string, {} for a dict).
    """

    def __init__(self, log: McapLog | str | Path, config: LoggingConfig | None = None, *, plant=None,
                 tf_frames: Sequence[str] = (), X_WR: RigidTransform | None = None, scenario_yaml: str = "",
                 status_stages: Sequence[str] | Mapping[str, object] = DEFAULT_STATUS_STAGES):
        super().__init__()
        self._config = config or LoggingConfig()
        c = self._config
        if c.joint_rate_hz <= 0 or c.poll_rate_hz <= 0:
            raise ValueError(f"logging rates must be positive (joint_rate_hz={c.joint_rate_hz}, "
                             f"poll_rate_hz={c.poll_rate_hz})")
        if isinstance(log, McapLog):
            self._log, self._owns_log = log, False
        else:
            self._log = McapLog(log, chunk_size=c.chunk_size_bytes, compression=c.compression,
                                flush_interval_s=c.flush_interval_s)
            self._owns_log = True
        self._plant = plant
        self._tf_frames = list(tf_frames)
        if plant is not None:
            if plant.num_positions() != 7:
                raise ValueError(f"the logger's plant must have the Panda's 7 positions, "
                                 f"it has {plant.num_positions()}")
            self._plant_context = plant.CreateDefaultContext()
            self._frames = [plant.GetFrameByName(name) for name in self._tf_frames]
        elif self._tf_frames:
            raise ValueError("tf_frames need a plant")
        self._X_WR = X_WR

        def abstract(name):
            return self.DeclareAbstractInputPort(name, Value[object](None))

        self._cloud_port = abstract("cloud")
        self._seg_port = abstract("segmentation")
        self._loc_port = abstract("localization")
        self._plan_port = abstract("plan")
        self._events_port = abstract("operator_events")
        self._clips_port = abstract("placed_clips")
        if not isinstance(status_stages, Mapping):
            status_stages = {stage: "" for stage in status_stages}
        self._status_ports = {stage: self.DeclareAbstractInputPort(f"{stage}_status", AbstractValue.Make(example))
                              for stage, example in status_stages.items()}
        self._state_port = self.DeclareVectorInputPort("panda.state_estimated", 14)
        self._position_port = self.DeclareVectorInputPort("panda.position", 7)
        # The status reflects the writer, not the Context: recompute it whenever time advances.
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(""), self._calc_status,
                                       prerequisites_of_calc={self.time_ticket()})

        self.DeclarePeriodicPublishEvent(1.0 / c.joint_rate_hz, 0.0, self._publish_joints)
        self.DeclarePeriodicPublishEvent(1.0 / c.poll_rate_hz, 0.0, self._publish_changes)
        self.DeclareForcedPublishEvent(self._publish_all)

        # What was logged already (see the class docs).
        self._last_capture = {"cloud": None, "segmentation": None, "localization": None}
        self._last_plan_id = None
        self._n_events = 0
        self._n_clips = 0
        self._last_status: dict[str, str] = {}
        self._static_logged = False
        if scenario_yaml:
            self._log.log_scenario(0.0, scenario_yaml)

    # -------------------------------------------------------------------------------------------------
    @property
    def mcap_log(self) -> McapLog:
        return self._log

    def close(self) -> None:
        """Finish the file (summary + footer) if this system owns it, else just flush it."""
        if self._owns_log:
            self._log.close()
        else:
            self._log.flush()

    def _calc_status(self, context, output):
        n = sum(self._log.message_counts.values())
        state = "closed" if self._log.closed else "logging"
        output.set_value(f"{state} to {self._log.path.name}: {n} messages")

    @staticmethod
    def _value(port, context):
        return port.Eval(context) if port.HasValue(context) else None

    # -------------------------------------------------------------------------------------------------
    def _publish_all(self, context):
        self._publish_joints(context)
        return self._publish_changes(context)

    def _publish_joints(self, context):
        if self._log.closed:
            return EventStatus.DidNothing()
        t = context.get_time()
        if not self._static_logged and self._X_WR is not None:
            self._log.log_transforms(t, [(WORLD_FRAME, "rcm", self._X_WR)])
        self._static_logged = True
        if self._state_port.HasValue(context):
            x = np.asarray(self._state_port.Eval(context), dtype=float)
            q, v = x[:7], x[7:]
            self._log.log_joint_states(t, q, v)
            # (On hardware the state is NaN until the first robot status arrives: no transforms then.)
            if self._plant is not None and self._frames and np.all(np.isfinite(q)):
                self._plant.SetPositions(self._plant_context, q)
                self._log.log_transforms(t, [(WORLD_FRAME, f.name(), f.CalcPoseInWorld(self._plant_context))
                                             for f in self._frames])
        if self._position_port.HasValue(context):
            self._log.log_joint_states(t, self._position_port.Eval(context), None, topic=TOPIC_COMMAND)
        return EventStatus.Succeeded()

    def _publish_changes(self, context):
        if self._log.closed:
            return EventStatus.DidNothing()
        t = context.get_time()
        c = self._config
        cloud = self._value(self._cloud_port, context)
        if cloud is not None and cloud.capture_id >= 0 and cloud.capture_id != self._last_capture["cloud"]:
            self._last_capture["cloud"] = cloud.capture_id
            if c.log_clouds:
                self._log.log_cloud(t, cloud)
            self._log.log_transforms(t, [(WORLD_FRAME, CAMERA_FRAME, cloud.X_WC)])
        seg = self._value(self._seg_port, context)
        if seg is not None and seg.capture_id >= 0 and seg.capture_id != self._last_capture["segmentation"]:
            self._last_capture["segmentation"] = seg.capture_id
            if c.log_segmentations:
                self._log.log_segmentation(t, seg)
        loc = self._value(self._loc_port, context)
        if loc is not None and loc.capture_id >= 0 and loc.capture_id != self._last_capture["localization"]:
            self._last_capture["localization"] = loc.capture_id
            self._log.log_localization(t, loc, c.spline_samples)
        plan = self._value(self._plan_port, context)
        if plan is not None and plan.plan_id != self._last_plan_id:
            self._last_plan_id = plan.plan_id
            self._log.log_plan(t, plan)
        events = self._value(self._events_port, context)
        if events is not None:
            events = list(events)
            if len(events) < self._n_events:  # a new list: start over
                self._n_events = 0
            for event in events[self._n_events:]:
                # A types.GateEvent is logged by its to_dict() (the fields of its type); a dict as it is.
                self._log.log_event(t, event.to_dict() if hasattr(event, "to_dict") else event)
            self._n_events = len(events)
        clips = self._value(self._clips_port, context)
        if clips is not None and len(clips) != self._n_clips:
            self._n_clips = len(clips)
            self._log.log_clips(t, [_clip_pose(clip) for clip in clips])
        for stage, port in self._status_ports.items():
            status = self._value(port, context)
            if status is None:
                continue
            if hasattr(status, "to_dict"):  # a types.ControllerStatus: logged as its fields
                status = status.to_dict()
            key = json.dumps(_jsonable(status), sort_keys=True)
            if key != self._last_status.get(stage):
                self._last_status[stage] = key
                self._log.log_status(t, stage, status)
        return EventStatus.Succeeded()
