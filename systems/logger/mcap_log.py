"""MCAP log of a lapclip run, with Foxglove schemas (pure writer and reader; no Drake systems).

Channels (all times are simulation time; ``log_time`` is when the logger saw the value, ``publish_time`` when
it was produced, e.g. a cloud's capture time; both in integer nanoseconds):

=============================  ==========================  ===============================================
topic                          schema (encoding)           content
=============================  ==========================  ===============================================
/camera/points                 foxglove.PointCloud (pb)    a capture's cloud, frame "camera" (C, metres);
                                                           fields x, y, z float32 and ``label`` uint8 (ground
                                                           truth class id; 255 = unknown); MCAP ``sequence`` =
                                                           capture_id
/camera/capture                lapclip.CameraCapture       capture_id, time_s, X_WC (4x4 row-major), n_points,
                               (json)                      labelled, reason
/perception/segmentation       foxglove.PointCloud (pb)    segmenter input points in "camera" with the
                                                           predicted ``label`` (0/1/2); sequence = capture_id
/perception/segmentation_info  lapclip.SegmentationInfo    capture_id, model_id, elapsed_s, n_points, reason,
                               (json)                      per-label counts
/perception/localization       lapclip.Localization        capture_id, per-vessel status, the six targets
                               (json)                      (vessel, index, fraction, found, p_W, tangent_W,
                                                           X_WT 4x4, flags)
/perception/scene              foxglove.SceneUpdate (pb)   entities in "world": ``spline/<vessel>`` (line
                                                           strip), ``target/<vessel>/<i>`` (sphere + x/y/z axis
                                                           arrows of X_WT, red/green/blue), ``plan/current``
                                                           (planned tip path), ``clip/<k>`` (placed clips, cubes)
/plan                          lapclip.Plan (json)         plan_id, vessel, index, ok, reason, duration_s,
                                                           t_insert_end_s, verification, n_samples
/tf                            foxglove.FrameTransform     parent -> child (world -> camera, world -> rcm,
                               (pb)                        world -> panda links / tip as available)
/panda/joint_states            foxglove.JointStates (pb)   measured q (rad) and v (rad/s) of panda_joint1..7
/panda/command                 foxglove.JointStates (pb)   commanded q (rad)
/operator/events               lapclip.OperatorEvent       one event dict per message (kind: approve, adjust,
                               (json)                      reacquire, close, abort, ...; plan_id, ...)
/status/<stage>                lapclip.Status (json)       {"stage", "status"}: the stage's status string, or
                                                           its status dict's keys merged in
/scenario                      foxglove.Log (pb)           the resolved scenario YAML, once, name "scenario"
=============================  ==========================  ===============================================

Interrupted runs: messages are collected into chunks of about ``chunk_size`` bytes; each full chunk is
written and the file flushed at once, and the open chunk is also closed and flushed when
``flush_interval_s`` of wall-clock time passed since the last flush. A run ended by Ctrl-C or an exception
closes the log (the caller's ``finally``, or this module's atexit hook), so the file is complete with its
summary. A process killed outright (SIGKILL, power loss) leaves a file whose records up to the last flushed
chunk are intact; only the summary (index, statistics) and the footer are missing. Such a file is read
sequentially with mcap's non-seeking reader (``mcap.reader.NonSeekingReader``), which stops at the cut
with ``mcap.exceptions.EndOfFile`` (or ``struct.error`` when the cut falls inside a record header);
``iter_log`` does exactly that and reports the truncation instead of raising. Foxglove and
``mcap recover`` also open such files.

This module holds the writer (:class:`McapLog`) and re-exports the rest of the log's API from the modules
that hold it: the channel names and times (channels.py), the Foxglove messages (foxglove_messages.py) and
reading and repair (reader.py).
"""

from __future__ import annotations

import atexit
import json
import time
import weakref
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from lapclip.systems.logger.channels import (
    CAMERA_FRAME,
    PANDA_JOINT_NAMES,
    TOPIC_CAPTURE,
    TOPIC_COMMAND,
    TOPIC_EVENTS,
    TOPIC_JOINT_STATES,
    TOPIC_LOCALIZATION,
    TOPIC_PLAN,
    TOPIC_POINTS,
    TOPIC_SCENARIO,
    TOPIC_SCENE,
    TOPIC_SEGMENTATION,
    TOPIC_SEGMENTATION_INFO,
    TOPIC_STATUS_PREFIX,
    TOPIC_TF,
    WORLD_FRAME,
    _jsonable,
    seconds_to_ns,
)
from lapclip.systems.logger.foxglove_messages import (
    _timestamp,
    clips_scene_update,
    decode_point_cloud,
    frame_transform_message,
    joint_states_message,
    localization_scene_update,
    plan_scene_update,
    point_cloud_message,
)
from lapclip.systems.logger.reader import LogMessage, LogReadResult, iter_log, repair_log

__all__ = [
    "CAMERA_FRAME", "PANDA_JOINT_NAMES", "TOPIC_CAPTURE", "TOPIC_COMMAND", "TOPIC_EVENTS", "TOPIC_JOINT_STATES",
    "TOPIC_LOCALIZATION", "TOPIC_PLAN", "TOPIC_POINTS", "TOPIC_SCENARIO", "TOPIC_SCENE", "TOPIC_SEGMENTATION",
    "TOPIC_SEGMENTATION_INFO", "TOPIC_STATUS_PREFIX", "TOPIC_TF", "WORLD_FRAME", "LogMessage", "LogReadResult",
    "McapLog", "clips_scene_update", "decode_point_cloud", "frame_transform_message", "iter_log",
    "joint_states_message", "localization_scene_update", "localization_to_dict", "plan_scene_update",
    "point_cloud_message", "repair_log", "seconds_to_ns",
]


def _json_schema(title: str) -> bytes:
    return json.dumps({"title": title, "type": "object"}).encode()


# ---------------------------------------------------------------------------------------------------------
# The writer.

_COMPRESSION = {"zstd": "ZSTD", "lz4": "LZ4", "none": "NONE"}


class McapLog:
    """Writes one MCAP file with the channels listed in this module's docstring.

    Args:
        path: output file (its folder is created).
        chunk_size: bytes per chunk; a full chunk is written and flushed at once (default 256 KiB).
        compression: "zstd", "lz4" or "none".
        flush_interval_s: wall-clock seconds after which the open chunk is closed and flushed at the next
            write (<= 0: only when full).

    All ``log_*`` methods take ``t_s``, the simulation time in seconds (log_time); ``publish_t_s`` defaults to it.
    ``close()`` writes the summary; it is also called at interpreter exit. Usable as a context manager.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 262144, compression: str = "zstd",
                 flush_interval_s: float = 1.0):
        from mcap.writer import CompressionType, Writer

        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=getattr(CompressionType, _COMPRESSION[compression]))
        self._writer.start(profile="", library="lapclip")
        self._file.flush()
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self.message_counts: dict[str, int] = {}
        self.closed = False
        ref = weakref.ref(self)
        self._atexit = lambda: ref() is not None and ref().close()
        atexit.register(self._atexit)

    # -- low level ------------------------------------------------------------------------------------------
    def _channel(self, topic: str, encoding: str, schema_name: str, schema_factory) -> int:
        if topic in self._channels:
            channel_id, name = self._channels[topic]
            if name != schema_name:
                raise ValueError(f"topic {topic!r} carries {name}, cannot write a {schema_name}")
            return channel_id
        if schema_name not in self._schemas:
            self._schemas[schema_name] = schema_factory()
        channel_id = self._writer.register_channel(topic=topic, message_encoding=encoding,
                                                   schema_id=self._schemas[schema_name])
        self._channels[topic] = (channel_id, schema_name)
        return channel_id

    def _add(self, channel_id: int, topic: str, data: bytes, t_s: float, publish_t_s: float | None,
             sequence: int):
        if self.closed:
            raise RuntimeError(f"MCAP log {self.path} is closed")
        t_ns = seconds_to_ns(t_s)
        pub_ns = t_ns if publish_t_s is None else seconds_to_ns(max(0.0, publish_t_s))
        self._writer.add_message(channel_id=channel_id, log_time=t_ns, data=data, publish_time=pub_ns,
                                 sequence=int(sequence) & 0xFFFFFFFF)
        self.message_counts[topic] = self.message_counts.get(topic, 0) + 1
        # A chunk that filled up was just written to the file object: push it to the OS now.
        self._file.flush()
        if self._flush_interval_s > 0 and time.monotonic() - self._last_flush > self._flush_interval_s:
            self.flush()

    def write_proto(self, topic: str, message, t_s: float, publish_t_s: float | None = None, sequence: int = 0):
        """Write a protobuf message (a Foxglove schema) on ``topic``."""
        from mcap_protobuf.schema import register_schema

        name = type(message).DESCRIPTOR.full_name
        cid = self._channel(topic, "protobuf", name, lambda: register_schema(self._writer, type(message)))
        self._add(cid, topic, message.SerializeToString(), t_s, publish_t_s, sequence)

    def write_json(self, topic: str, obj: Any, t_s: float, publish_t_s: float | None = None, sequence: int = 0,
                   schema_name: str = "lapclip.Json"):
        """Write a JSON object on ``topic`` (numpy arrays and RigidTransforms converted; NaN -> null)."""
        cid = self._channel(topic, "json", schema_name,
                            lambda: self._writer.register_schema(schema_name, "jsonschema",
                                                                 _json_schema(schema_name)))
        self._add(cid, topic, json.dumps(_jsonable(obj)).encode(), t_s, publish_t_s, sequence)

    def flush(self):
        """Close the open chunk and flush the file (the file stays readable up to here if the run dies)."""
        if not self.closed:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def close(self):
        """Write the open chunk, the summary and the footer, and close the file. Idempotent."""
        if self.closed:
            return
        self._writer.finish()
        self._file.close()
        self.closed = True
        atexit.unregister(self._atexit)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- typed helpers -------------------------------------------------------------------------------------
    def log_cloud(self, t_s: float, cloud) -> None:
        """A types.Cloud: /camera/points (ground-truth labels, or 255) and /camera/capture."""
        self.write_proto(TOPIC_POINTS, point_cloud_message(cloud.points, cloud.labels, cloud.time), t_s,
                         cloud.time, sequence=cloud.capture_id)
        self.write_json(TOPIC_CAPTURE, {"capture_id": cloud.capture_id, "time_s": cloud.time,
                                        "X_WC": cloud.X_WC, "n_points": len(cloud.points),
                                        "labelled": cloud.labels is not None, "reason": cloud.reason},
                        t_s, cloud.time, sequence=cloud.capture_id, schema_name="lapclip.CameraCapture")

    def log_segmentation(self, t_s: float, seg) -> None:
        """A types.Segmentation: /perception/segmentation (predicted labels) and /perception/segmentation_info."""
        labels = np.asarray(seg.labels).reshape(-1)
        if len(labels) == len(seg.points):
            self.write_proto(TOPIC_SEGMENTATION, point_cloud_message(seg.points, labels, t_s), t_s,
                             sequence=seg.capture_id)
        counts = {str(c): int(n) for c, n in zip(*np.unique(labels, return_counts=True))}
        self.write_json(TOPIC_SEGMENTATION_INFO, {
            "capture_id": seg.capture_id, "model_id": seg.model_id, "elapsed_s": seg.elapsed_s,
            "n_points": len(seg.points), "X_WC": seg.X_WC, "reason": seg.reason, "label_counts": counts},
            t_s, sequence=seg.capture_id, schema_name="lapclip.SegmentationInfo")

    def log_localization(self, t_s: float, loc, spline_samples: int = 100) -> None:
        """A types.Localization: /perception/localization (JSON) and its scene entities."""
        self.write_json(TOPIC_LOCALIZATION, localization_to_dict(loc), t_s, sequence=max(loc.capture_id, 0),
                        schema_name="lapclip.Localization")
        self.write_proto(TOPIC_SCENE, localization_scene_update(t_s, loc, spline_samples), t_s)

    def log_plan(self, t_s: float, plan) -> None:
        """A types.Plan: /plan (JSON summary) and the ``plan/current`` scene entity."""
        self.write_json(TOPIC_PLAN, {
            "plan_id": plan.plan_id, "vessel": plan.vessel, "index": plan.index, "ok": plan.ok,
            "reason": plan.reason, "duration_s": plan.duration_s, "t_insert_end_s": plan.t_insert_end_s,
            "X_WT_target": plan.X_WT_target, "n_samples": len(plan.t_s), "verification": plan.verification},
            t_s, schema_name="lapclip.Plan")
        self.write_proto(TOPIC_SCENE, plan_scene_update(t_s, plan), t_s)

    def log_clips(self, t_s: float, clips_X_WT: list) -> None:
        """All clips placed so far (RigidTransforms X_WT) as ``clip/<k>`` cubes."""
        self.write_proto(TOPIC_SCENE, clips_scene_update(t_s, clips_X_WT), t_s)

    def log_transforms(self, t_s: float, transforms: Iterable[tuple[str, str, Any]]) -> None:
        """(parent, child, X_PC) triples on /tf, one FrameTransform message each."""
        for parent, child, X in transforms:
            self.write_proto(TOPIC_TF, frame_transform_message(t_s, parent, child, X), t_s)

    def log_joint_states(self, t_s: float, q, v=None, topic: str = TOPIC_JOINT_STATES) -> None:
        """Panda joint positions (rad) and velocities (rad/s) as foxglove.JointStates."""
        self.write_proto(topic, joint_states_message(t_s, q, v), t_s)

    def log_event(self, t_s: float, event: dict) -> None:
        """One operator event dict on /operator/events."""
        self.write_json(TOPIC_EVENTS, event, t_s, schema_name="lapclip.OperatorEvent")

    def log_status(self, t_s: float, stage: str, status) -> None:
        """A stage's status (str, or dict merged into the message) on /status/<stage>."""
        body = {"stage": stage}
        if isinstance(status, dict):
            body.update(status)
        else:
            body["status"] = str(status)
        self.write_json(TOPIC_STATUS_PREFIX + stage, body, t_s, schema_name="lapclip.Status")

    def log_scenario(self, t_s: float, scenario_yaml: str) -> None:
        """The resolved scenario YAML, as a foxglove.Log (level INFO, name "scenario")."""
        from foxglove_schemas_protobuf.Log_pb2 import Log

        self.write_proto(TOPIC_SCENARIO, Log(timestamp=_timestamp(t_s), level=Log.INFO, message=scenario_yaml,
                                             name="scenario"), t_s)


def localization_to_dict(loc) -> dict:
    """JSON-ready summary of a types.Localization (targets and per-vessel status; no spline objects)."""
    return {
        "capture_id": loc.capture_id,
        "status": {v: _jsonable(s) for v, s in loc.status.items()},
        "splines_found": {v: s is not None for v, s in loc.splines_W.items()},
        "targets": [{"vessel": t.vessel, "index": t.index, "fraction": t.fraction, "found": bool(t.found),
                     "p_W": t.p_W, "tangent_W": t.tangent_W, "X_WT": t.X_WT, "flags": list(t.flags)}
                    for t in loc.targets],
    }
