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
``iter_log`` below does exactly that and reports the truncation instead of raising. Foxglove and
``mcap recover`` also open such files.
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import time
import weakref
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

PANDA_JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
WORLD_FRAME = "world"
CAMERA_FRAME = "camera"

TOPIC_POINTS = "/camera/points"
TOPIC_CAPTURE = "/camera/capture"
TOPIC_SEGMENTATION = "/perception/segmentation"
TOPIC_SEGMENTATION_INFO = "/perception/segmentation_info"
TOPIC_LOCALIZATION = "/perception/localization"
TOPIC_SCENE = "/perception/scene"
TOPIC_PLAN = "/plan"
TOPIC_TF = "/tf"
TOPIC_JOINT_STATES = "/panda/joint_states"
TOPIC_COMMAND = "/panda/command"
TOPIC_EVENTS = "/operator/events"
TOPIC_STATUS_PREFIX = "/status/"
TOPIC_SCENARIO = "/scenario"


def seconds_to_ns(t_s: float) -> int:
    """Simulation time (s) -> integer nanoseconds (>= 0) as MCAP stores it."""
    if not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"log time must be a finite, non-negative number of seconds, got {t_s}")
    return int(round(t_s * 1e9))


def _jsonable(obj: Any) -> Any:
    """Convert numpy values, RigidTransforms, tuples and dataclass-like objects into JSON types."""
    from pydrake.math import RigidTransform

    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None  # JSON has no NaN: missing values are null
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, RigidTransform):
        return _jsonable(obj.GetAsMatrix4())
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    if hasattr(obj, "__dataclass_fields__"):
        return {k: _jsonable(getattr(obj, k)) for k in obj.__dataclass_fields__}
    return str(obj)


def _json_schema(title: str) -> bytes:
    return json.dumps({"title": title, "type": "object"}).encode()


# ---------------------------------------------------------------------------------------------------------
# Foxglove message builders (pure functions, each unit-tested through the writer).


def _timestamp(t_s: float):
    from google.protobuf.timestamp_pb2 import Timestamp

    ts = Timestamp()
    ts.FromNanoseconds(seconds_to_ns(t_s))
    return ts


def _pose(X):
    """foxglove.Pose of a RigidTransform (or None -> identity)."""
    from foxglove_schemas_protobuf.Pose_pb2 import Pose
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    if X is None:
        return Pose(position=Vector3(x=0, y=0, z=0), orientation=Quaternion(x=0, y=0, z=0, w=1))
    p = X.translation()
    q = X.rotation().ToQuaternion()
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(x=q.x(), y=q.y(), z=q.z(), w=q.w()))


def _color(rgb, a: float = 1.0):
    from foxglove_schemas_protobuf.Color_pb2 import Color

    return Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def point_cloud_message(points: np.ndarray, labels: np.ndarray | None, t_s: float, frame_id: str = CAMERA_FRAME):
    """A foxglove.PointCloud with float32 x, y, z and a uint8 ``label`` per point (stride 16 bytes).

    Args:
        points: (N, 3) metres in ``frame_id``.
        labels: (N,) class ids, or None (written as 255, unknown).
        t_s: timestamp, seconds.
    """
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    from lapclip.systems.viz.common import UNKNOWN_LABEL

    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(points)
    if labels is None:
        labels = np.full(n, UNKNOWN_LABEL, np.uint8)
    labels = np.asarray(labels).reshape(-1)
    if len(labels) != n:
        raise ValueError(f"point cloud has {n} points but {len(labels)} labels")
    rec = np.zeros(n, dtype=np.dtype({"names": ["x", "y", "z", "label"],
                                      "formats": ["<f4", "<f4", "<f4", "u1"],
                                      "offsets": [0, 4, 8, 12], "itemsize": 16}))
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["label"] = np.clip(labels, 0, 255).astype(np.uint8)
    F = PackedElementField
    return PointCloud(
        timestamp=_timestamp(t_s), frame_id=frame_id, pose=_pose(None), point_stride=16,
        fields=[F(name="x", offset=0, type=F.FLOAT32), F(name="y", offset=4, type=F.FLOAT32),
                F(name="z", offset=8, type=F.FLOAT32), F(name="label", offset=12, type=F.UINT8)],
        data=rec.tobytes())


def decode_point_cloud(msg) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``point_cloud_message`` for any PointCloud with float32 x/y/z and a uint8/float32 label.

    Returns:
        points (N, 3) float32 and labels (N,) uint8 (255 where the cloud has no label field).
    """
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField as F

    types = {F.FLOAT32: "<f4", F.FLOAT64: "<f8", F.UINT8: "u1", F.INT32: "<i4", F.UINT32: "<u4",
             F.UINT16: "<u2", F.INT16: "<i2", F.INT8: "i1"}
    fields = {f.name: f for f in msg.fields}
    for axis in "xyz":
        if axis not in fields:
            raise ValueError(f"point cloud has no {axis!r} field")
    names = list(fields)
    dt = np.dtype({"names": names, "formats": [types[fields[k].type] for k in names],
                   "offsets": [fields[k].offset for k in names], "itemsize": msg.point_stride})
    rec = np.frombuffer(msg.data, dtype=dt)
    points = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    labels = rec["label"].astype(np.uint8) if "label" in fields else np.full(len(rec), 255, np.uint8)
    return points, labels


def frame_transform_message(t_s: float, parent: str, child: str, X_PC):
    """foxglove.FrameTransform: the pose X_PC of ``child`` in ``parent``."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    pose = _pose(X_PC)
    return FrameTransform(timestamp=_timestamp(t_s), parent_frame_id=parent, child_frame_id=child,
                          translation=pose.position, rotation=pose.orientation)


def joint_states_message(t_s: float, q: np.ndarray, v: np.ndarray | None = None,
                         names: Iterable[str] = PANDA_JOINT_NAMES):
    """foxglove.JointStates with position (rad) and, when given, velocity (rad/s)."""
    from foxglove_schemas_protobuf.JointState_pb2 import JointState
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

    names = list(names)
    q = np.asarray(q, dtype=float).reshape(-1)
    if len(q) != len(names):
        raise ValueError(f"{len(q)} joint positions for {len(names)} joint names")
    joints = []
    for i, name in enumerate(names):
        js = JointState(name=name, position=float(q[i]))
        if v is not None:
            js.velocity = float(np.asarray(v).reshape(-1)[i])
        joints.append(js)
    return JointStates(timestamp=_timestamp(t_s), joints=joints)


def _axis_arrows(X_WT, length: float = 0.02):
    """Three foxglove.ArrowPrimitive along the x (red), y (green), z (blue) axes of X_WT."""
    from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
    from pydrake.math import RigidTransform, RollPitchYaw

    # An ArrowPrimitive points along its pose's +x axis: rotate x onto y (RotZ(pi/2)) and onto z (RotY(-pi/2)).
    to_axis = [RigidTransform(), RigidTransform(RollPitchYaw(0, 0, np.pi / 2), np.zeros(3)),
               RigidTransform(RollPitchYaw(0, -np.pi / 2, 0), np.zeros(3))]
    colors = [(1, 0, 0), (0, 1, 0), (0, 0, 1)]
    return [ArrowPrimitive(pose=_pose(X_WT @ X_axis), shaft_length=0.75 * length, shaft_diameter=0.1 * length,
                           head_length=0.25 * length, head_diameter=0.2 * length, color=_color(c))
            for X_axis, c in zip(to_axis, colors)]


def _points3(pts):
    from foxglove_schemas_protobuf.Point3_pb2 import Point3

    return [Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in np.asarray(pts).reshape(-1, 3)]


def _kv(metadata: dict):
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair

    return [KeyValuePair(key=str(k), value=str(v)) for k, v in metadata.items()]


def localization_scene_update(t_s: float, localization, spline_samples: int = 100):
    """foxglove.SceneUpdate for a types.Localization: world-frame splines and the clip targets.

    Entities ``spline/<vessel>`` (LINE_STRIP, the vessel's target-label colour) and
    ``target/<vessel>/<index>`` (a 4 mm sphere at p_W and the axes of X_WT). Vessels without a spline and
    targets not found are deleted from the scene (a SceneEntityDeletion by id).
    """
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    from lapclip.systems.types import VESSEL_TARGET_LABEL, VESSELS
    from lapclip.systems.viz.common import CLASS_COLORS_RGB, sample_curve

    ts = _timestamp(t_s)
    entities, deletions = [], []
    for vessel in sorted(set(VESSELS) | set(localization.splines_W)):
        pts = sample_curve(localization.splines_W.get(vessel), spline_samples)
        eid = f"spline/{vessel}"
        if pts is None or len(pts) < 2 or not np.all(np.isfinite(pts)):
            deletions.append(SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletion.MATCHING_ID, id=eid))
            continue
        rgb = CLASS_COLORS_RGB[VESSEL_TARGET_LABEL.get(vessel, 0)]
        line = LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=_pose(None), thickness=0.002,
                             scale_invariant=False, points=_points3(pts), color=_color(rgb))
        entities.append(SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id=eid, lines=[line],
                                    metadata=_kv({"capture_id": localization.capture_id})))
    for target in localization.targets:
        eid = f"target/{target.vessel}/{target.index}"
        p = np.asarray(target.p_W, dtype=float)
        if not target.found or not np.all(np.isfinite(p)):
            deletions.append(SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletion.MATCHING_ID, id=eid))
            continue
        from pydrake.math import RigidTransform

        sphere = SpherePrimitive(pose=_pose(RigidTransform(p)), size=Vector3(x=0.004, y=0.004, z=0.004),
                                 color=_color((1.0, 0.6, 0.0), 0.9))
        entities.append(SceneEntity(
            timestamp=ts, frame_id=WORLD_FRAME, id=eid, spheres=[sphere], arrows=_axis_arrows(target.X_WT),
            metadata=_kv({"fraction": target.fraction, "flags": "; ".join(target.flags),
                          "capture_id": localization.capture_id})))
    return SceneUpdate(deletions=deletions, entities=entities)


def plan_scene_update(t_s: float, plan):
    """foxglove.SceneUpdate with entity ``plan/current``: the planned tip path p_WT (LINE_STRIP; green when the
    plan passed verification, red otherwise) and the axes of its target pose."""
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    ts = _timestamp(t_s)
    pts = np.asarray(plan.p_WT, dtype=float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    rgb = (0.1, 0.9, 0.2) if plan.ok else (1.0, 0.1, 0.1)
    lines = []
    if len(pts) >= 2:
        lines = [LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=_pose(None), thickness=0.0015,
                               points=_points3(pts), color=_color(rgb))]
    entity = SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="plan/current", lines=lines,
                         arrows=_axis_arrows(plan.X_WT_target, 0.03),
                         metadata=_kv({"plan_id": plan.plan_id, "vessel": plan.vessel, "index": plan.index,
                                       "ok": plan.ok, "reason": plan.reason}))
    return SceneUpdate(entities=[entity])


def clips_scene_update(t_s: float, clips_X_WT: list):
    """foxglove.SceneUpdate with one cube entity ``clip/<k>`` per placed clip (a closed clip: 9 x 1.5 x 2 mm
    box, long side along T's x axis, across the vessel), in the order placed."""
    from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    ts = _timestamp(t_s)
    entities = [SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id=f"clip/{k}",
                            cubes=[CubePrimitive(pose=_pose(X), size=Vector3(x=0.009, y=0.0015, z=0.002),
                                                 color=_color((0.75, 0.75, 0.8)))])
                for k, X in enumerate(clips_X_WT)]
    return SceneUpdate(entities=entities)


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


# ---------------------------------------------------------------------------------------------------------
# Reading.


class _JsonDecoderFactory:
    """mcap DecoderFactory for the log's JSON channels."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


@dataclass
class LogMessage:
    """One decoded message: topic, schema name, log/publish time (ns), sequence and the decoded value
    (a protobuf message for Foxglove channels, a dict for JSON channels)."""

    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    value: Any


@dataclass
class LogReadResult:
    """What ``iter_log`` found besides the messages: ``truncated`` when the file ended before its footer
    (an interrupted run), ``error`` the reader's message then."""

    truncated: bool = False
    error: str = ""
    topics: set = field(default_factory=set)


def iter_log(path: str | Path, topics: Iterable[str] | None = None,
             result: LogReadResult | None = None) -> Iterator[LogMessage]:
    """Decode the messages of an MCAP log in file order, tolerating a truncated file.

    Uses mcap's non-seeking reader, which needs no summary, so an interrupted run's file is read up to its
    last complete record; the truncation is then recorded in ``result`` (if given) and logged, not raised.

    Raises:
        FileNotFoundError: no such file. ``ValueError``: not an MCAP file.
    """
    import struct

    from mcap.exceptions import EndOfFile, InvalidMagic, McapError
    from mcap.reader import NonSeekingReader
    from mcap_protobuf.decoder import DecoderFactory

    path = Path(path)
    result = result if result is not None else LogReadResult()
    topics = None if topics is None else list(topics)
    if path.stat().st_size < 8:  # not even the magic: a run killed at once
        result.truncated, result.error = True, "file shorter than the MCAP magic"
        return
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, decoder_factories=[DecoderFactory(), _JsonDecoderFactory()])
        try:
            for schema, channel, message, value in reader.iter_decoded_messages(topics=topics,
                                                                                  log_time_order=False):
                result.topics.add(channel.topic)
                yield LogMessage(channel.topic, schema.name if schema else "", message.log_time,
                                 message.publish_time, message.sequence, value)
        except InvalidMagic as e:
            raise ValueError(f"{path} is not an MCAP file ({e})") from None
        except (EndOfFile, McapError, EOFError, struct.error) as e:
            result.truncated = True
            result.error = f"{type(e).__name__}: {e}"
            log.warning("MCAP log %s ends early (interrupted run?): %s", path, result.error)


def repair_log(src: str | Path, dst: str | Path | None = None) -> dict:
    """Rewrite an interrupted (e.g. SIGKILLed) MCAP log as a complete, indexed file.

    A killed run leaves chunks but no summary: only streaming readers can read it. This copies every
    complete message (schemas, channels, times and sequence numbers unchanged) into a new file with a
    summary and indexes, written atomically to ``dst`` (default: ``src`` itself, replaced once the copy
    is complete; the original bytes are never lost half-way).

    Returns:
        {"messages", "channels", "truncated", "error"}.
    Raises:
        FileNotFoundError, ValueError (not an MCAP file).
    """
    import os
    import struct

    from mcap.exceptions import EndOfFile, InvalidMagic, McapError
    from mcap.reader import NonSeekingReader
    from mcap.writer import CompressionType, Writer

    src = Path(src)
    dst = Path(dst) if dst is not None else src
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no such file")
    tmp = dst.with_name(f".{dst.name}.repair-tmp")
    n, truncated, error = 0, False, ""
    schemas, channels = {}, {}
    with open(src, "rb") as f, open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library="lapclip repair_log")
        reader = NonSeekingReader(f)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in channels:
                    channels[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, schemas.get(channel.schema_id, 0),
                        dict(channel.metadata))
                writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                                   message.sequence)
                n += 1
        except InvalidMagic as e:
            out.close()
            tmp.unlink(missing_ok=True)
            raise ValueError(f"{src} is not an MCAP file ({e})") from None
        except (EndOfFile, McapError, EOFError, struct.error) as e:
            truncated, error = True, f"{type(e).__name__}: {e}"
        writer.finish()
    os.replace(tmp, dst)
    return {"messages": n, "channels": len(channels), "truncated": truncated, "error": error}
