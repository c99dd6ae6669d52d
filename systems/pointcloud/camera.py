"""Rendering depth and label images with Drake and turning them into labelled points.

The pieces, from pure to Drake-bound:

* :func:`render_intrinsics` scales a :class:`CameraConfig`'s intrinsics to its render resolution.
* :func:`camera_pose` and :func:`believed_camera_pose` give a CameraConfig's ``X_WC`` (the look-at pose is
  :func:`lapclip.systems.geometry.look_at_pose`; frame C as Drake's RgbdSensor: +z forward, +x right,
  +y down).
* :func:`depth_to_points` back-projects a depth image (H, W) float32 m into points in C.
* :func:`label_targets` relabels vessel points (classes 5/6) that lie within ``half_length`` of the
  vessel's target centre *measured along the centreline* (:func:`lapclip.systems.geometry.project_onto_polyline`)
  as target classes 1/2.
* :class:`CloudRenderer` owns one SceneGraph + RgbdSensor diagram with a headless RenderEngineVtk and
  renders depth (float32, m) and label images (mapped to class ids with ``render_labels_to_classes``).

Design note (measured on the 2-core machine, 480x300 render): building a fresh diagram per phantom
(SceneGraph, renderer, RgbdSensor, geometry) and rendering it once costs about 20 ms, while the first
render of a process costs ~0.1-0.45 s (VTK start-up, paid once). So the renderer is kept per process and
:meth:`CloudRenderer.set_scene` rebuilds the small diagram when the phantom changes; camera poses change
through ``RgbdSensor.SetX_PB`` on the same context.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from pydrake.geometry import (
    ClippingRange,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
    SceneGraph,
)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from lapclip.systems.geometry import TARGET_HALF_LENGTH_M, look_at_pose, project_onto_polyline
from lapclip.systems.pointcloud.config import CameraConfig
from lapclip.systems.types import (
    ARTERY_OTHER,
    DUCT_OTHER,
    VESSEL_TARGET_LABEL,
    render_labels_to_classes,
)

RENDERER_NAME = "lapclip_vtk"
# Source class of each vessel (outside its target region).
VESSEL_OTHER_LABEL = {"cystic_duct": DUCT_OTHER, "cystic_artery": ARTERY_OTHER}


def render_intrinsics(camera: CameraConfig, render_scale: float | None = None) -> list[float]:
    """Intrinsics ``[width, height, fx, fy, cx, cy]`` of the image actually rendered.

    Drake's image coordinates put pixel (u, v)'s centre at (u + 0.5, v + 0.5) (checked by rendering a
    tilted plane), so scaling the resolution by s scales the principal point as ``c' = c s``.
    """
    s = camera.render_scale if render_scale is None else render_scale
    if not 0.0 < s <= 4.0:
        raise ValueError(f"render_scale must be in (0, 4], got {s}")
    w = max(1, int(round(camera.width * s)))
    h = max(1, int(round(camera.height * s)))
    sx, sy = w / camera.width, h / camera.height
    return [float(w), float(h), camera.fx * sx, camera.fy * sy, camera.cx * sx, camera.cy * sy]


def intrinsics_matrix(intrinsics) -> np.ndarray:
    """3x3 pinhole matrix K from ``[width, height, fx, fy, cx, cy]``."""
    _, _, fx, fy, cx, cy = (float(v) for v in intrinsics)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def camera_pose(camera) -> RigidTransform:
    """X_WC of a CameraConfig: ``position`` with ``rpy_deg`` when given (a calibrated pose), else the
    look-at orientation towards ``look_at``."""
    if len(camera.rpy_deg) not in (0, 3):
        raise ValueError(f"camera.rpy_deg must be empty or [roll, pitch, yaw], got {list(camera.rpy_deg)}")
    if len(camera.rpy_deg) == 3:
        return RigidTransform(RollPitchYaw(np.radians(np.asarray(camera.rpy_deg, float))),
                              np.asarray(camera.position, float))
    return look_at_pose(camera.position, camera.look_at)


def believed_camera_pose(camera) -> RigidTransform:
    """The X_WC the pipeline is given in simulation: camera_pose(camera) with the scenario's
    calibration_error applied (position in W, rotation about C's axes)."""
    X = camera_pose(camera)
    err = getattr(camera, "calibration_error", None)
    if err is None:
        return X
    dp = np.asarray(err.position_m, float).reshape(3)
    rpy = np.radians(np.asarray(err.rpy_deg, float).reshape(3))
    if not np.any(dp) and not np.any(rpy):
        return X
    R = X.rotation().multiply(RotationMatrix(RollPitchYaw(rpy)))
    return RigidTransform(R, X.translation() + dp)


def depth_to_points(depth: np.ndarray, K: np.ndarray, native: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image into camera-frame points.

    Args:
        depth: (H, W) or (H, W, 1) float depth along C's +z, m; missing returns are NaN, inf, or <= 0.
        K: (3, 3) pinhole matrix (or ``[width, height, fx, fy, cx, cy]``).
        native: by the C++ kernel where it is built (the same points and mask); False: numpy's operators.

    Returns:
        points_C: (N, 3) float32, m, frame C, one per valid pixel in row-major order.
        valid: (H, W) bool mask of the pixels that produced a point.
    """
    depth = np.asarray(depth, np.float32)
    if depth.ndim == 3:
        depth = depth[..., 0]
    if np.asarray(K).shape != (3, 3):
        K = intrinsics_matrix(K)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if native:
        from lapclip.systems.native import kernels

        k = kernels()
        if k is not None:  # native/cloud_kernels.cpp: the same arithmetic in one pass
            return k.depth_points(depth, float(fx), float(fy), float(cx), float(cy))
    valid = np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(valid)
    z = depth[v, u]
    pts = np.empty((len(z), 3), np.float32)
    # Drake's renderer casts pixel (u, v) through its centre at (u + 0.5, v + 0.5) in image coordinates
    # (CameraInfo's principal point is in those coordinates): back-project through the same point.
    pts[:, 0] = (u + 0.5 - cx) / fx * z
    pts[:, 1] = (v + 0.5 - cy) / fy * z
    pts[:, 2] = z
    return pts, valid


def label_targets(points_C: np.ndarray, labels: np.ndarray, centrelines_C: Mapping[str, np.ndarray],
                  centres: Mapping[str, np.ndarray], half_length: float = TARGET_HALF_LENGTH_M,
                  radii: Mapping[str, float] | None = None, tolerance: float = 0.002) -> np.ndarray:
    """Relabel vessel points near each vessel's target centre as target classes.

    A point of class 5 (cystic duct) or 6 (cystic artery) becomes 1 or 2 when its closest point on the
    vessel's centreline lies within ``half_length`` of the target centre's closest point, measured as
    arc length along the centreline (not a 3D ball), and (if ``radii`` is given) it lies within
    ``radius + tolerance`` of the centreline.

    Args:
        points_C: (N, 3) m. labels: (N,) 7-class ids.
        centrelines_C: vessel name -> (M, 3) centreline, m, same frame as the points.
        centres: vessel name -> (3,) target-region centre, m (projected onto the centreline).
        half_length: half the target region's length along the vessel, m (30 mm).
        radii: vessel name -> radius, m; None skips the distance check.
        tolerance: allowance on the distance check for noise and tessellation, m.

    Returns:
        (N,) uint8 labels with target classes set.
    """
    out = np.asarray(labels).astype(np.uint8).copy()
    for vessel, line in centrelines_C.items():
        other = VESSEL_OTHER_LABEL[vessel]
        sel = np.flatnonzero(out == other)
        if len(sel) == 0:
            continue
        s, d = project_onto_polyline(points_C[sel], line)
        s_c, _ = project_onto_polyline(np.asarray(centres[vessel], float)[None], line)
        hit = np.abs(s - s_c[0]) <= half_length
        if radii is not None:
            hit &= d <= float(radii[vessel]) + tolerance
        out[sel[hit]] = VESSEL_TARGET_LABEL[vessel]
    return out


class CloudRenderer:
    """Headless depth + label rendering of one scene from any camera pose (Drake RgbdSensor, VTK).

    Usage::

        renderer = CloudRenderer(camera_config)          # once per process
        renderer.set_scene(lambda sg: AddPhantomGeometry(sg, phantom, X_WP))
        depth, classes = renderer.render(X_WC)           # (H, W) float32 m, (H, W) uint8

    ``set_scene`` takes a callable that registers geometry on a fresh SceneGraph (perception labels
    ``CLASS_RENDER_LABEL_OFFSET + class``); any other label renders as background.
    """

    def __init__(self, camera: CameraConfig, render_scale: float | None = None,
                 clip_near: float = 0.01, clip_far: float = 5.0):
        self.camera = camera
        self.intrinsics = render_intrinsics(camera, render_scale)
        w, h, fx, fy, cx, cy = self.intrinsics
        if not 0 < camera.depth_min < camera.depth_max:
            raise ValueError(f"camera depth range must satisfy 0 < min < max, got "
                             f"[{camera.depth_min}, {camera.depth_max}]")
        self._core = RenderCameraCore(RENDERER_NAME, CameraInfo(int(w), int(h), fx, fy, cx, cy),
                                      ClippingRange(clip_near, max(clip_far, camera.depth_max * 1.5)),
                                      RigidTransform())
        self._depth_camera = DepthRenderCamera(self._core, DepthRange(camera.depth_min,
                                                                      camera.depth_max))
        self._diagram = None
        self._sensor = None
        self._sensor_context = None

    @property
    def K(self) -> np.ndarray:
        return intrinsics_matrix(self.intrinsics)

    def set_scene(self, add_geometry: Callable[[SceneGraph], object]):
        """Build the render diagram around the geometry ``add_geometry(scene_graph)`` registers.

        Returns what ``add_geometry`` returned.
        """
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(RenderEngineVtkParams()))
        result = add_geometry(scene_graph)
        sensor = builder.AddSystem(RgbdSensor(scene_graph.world_frame_id(), RigidTransform(),
                                              self._depth_camera, False))
        builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
        self._diagram = builder.Build()
        context = self._diagram.CreateDefaultContext()
        self._context = context
        self._sensor = sensor
        self._sensor_context = sensor.GetMyMutableContextFromRoot(context)
        return result

    def render(self, X_WC: RigidTransform) -> tuple[np.ndarray, np.ndarray]:
        """Render from camera pose X_WC.

        Returns:
            depth: (H, W) float32 depth along C's +z, m; NaN where there is no return (outside the
                camera's depth range).
            classes: (H, W) uint8 class ids (render labels mapped by ``render_labels_to_classes``).
        """
        if self._sensor is None:
            raise RuntimeError("CloudRenderer.render called before set_scene")
        self._sensor.SetX_PB(self._sensor_context, X_WC)
        depth = np.array(self._sensor.depth_image_32F_output_port().Eval(self._sensor_context).data,
                         np.float32)[..., 0]
        label = np.array(self._sensor.label_image_output_port().Eval(self._sensor_context).data)[..., 0]
        depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
        return depth, render_labels_to_classes(label)
