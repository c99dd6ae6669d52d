"""Foxglove protobuf messages of the log's channels (pure functions; the writer is lapclip.systems.logger.mcap_log).

Point clouds (``foxglove.PointCloud``: float32 x, y, z and a uint8 ``label``), frame transforms, joint
states and the scene updates of the perception stages (splines, clip targets, the planned tip path,
placed clips), all in metres, radians and seconds. The protobuf modules are imported inside the
functions, so importing this module is cheap.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from lapclip.systems.logger.channels import CAMERA_FRAME, PANDA_JOINT_NAMES, WORLD_FRAME, seconds_to_ns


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
