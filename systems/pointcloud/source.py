"""Point-cloud source systems: the live camera path and a file replay path.

Both emit a :class:`lapclip.systems.types.Cloud` (preprocessed points in the camera frame C, with a
capture id) on an abstract output port, plus a status string. Captures happen in an unrestricted
update event, either when the ``capture_request`` counter input increases (a trigger) or periodically
(``period_s`` > 0); output ports only read the state. Bad input (an empty or NaN cloud, an unreadable
file) gives a Cloud with ``reason`` set, never an exception.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.perception import PointCloud
from pydrake.systems.framework import EventStatus, LeafSystem

from lapclip.systems.pointcloud.config import PreprocessConfig
from lapclip.systems.pointcloud.preprocess import preprocess
from lapclip.systems.types import Cloud

log = logging.getLogger(__name__)


def cloud_from_points(points_C: np.ndarray, X_WC: RigidTransform, config: PreprocessConfig,
                      labels: np.ndarray | None = None, time: float = 0.0,
                      capture_id: int = 0) -> Cloud:
    """Preprocess raw camera points (N, 3) m in C into a Cloud; never raises for bad points.

    Non-finite rows (Drake marks missing returns with NaN/inf) are dropped; an empty result gives a
    Cloud with ``reason`` set.
    """
    pts = np.asarray(points_C)
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    pts = pts.reshape(-1, 3)
    n_raw = len(pts)
    if n_raw == 0:
        return Cloud(X_WC=X_WC, time=time, capture_id=capture_id, reason="camera returned no points")
    # No separate finite filter: the crop drops NaN/inf rows (a float64 copy and a row filter of a
    # 560k-point capture cost ~30 ms, the crop on the camera's float32 points ~9 ms).
    try:
        p, lab = preprocess(pts, None if labels is None else np.asarray(labels).reshape(-1), X_WC, config)
    except ValueError as e:
        return Cloud(X_WC=X_WC, time=time, capture_id=capture_id, reason=f"preprocessing failed: {e}")
    if len(p) == 0:
        n_finite = int(np.count_nonzero(np.all(np.isfinite(pts), axis=1)))
        if n_finite == 0:
            return Cloud(X_WC=X_WC, time=time, capture_id=capture_id,
                         reason=f"camera returned no valid points (all {n_raw} NaN/inf)")
        return Cloud(X_WC=X_WC, time=time, capture_id=capture_id,
                     reason=f"no points left after preprocessing ({n_finite} valid raw points; "
                            "check the crop box)")
    return Cloud(points=p, X_WC=X_WC, time=time, labels=lab, capture_id=capture_id, reason="")


def request_increased(last: int, request: int) -> bool:
    """Whether a capture-request counter asks for a capture: it rose above the last value seen
    (``last`` = -1 before the first poll, when any positive counter asks for one)."""
    return request > last if last >= 0 else request > 0


def _cloud_status(cloud: Cloud, n_raw: int | None = None) -> str:
    if cloud.capture_id < 0:
        return "waiting for a capture request"
    if cloud.reason:
        return f"capture {cloud.capture_id}: {cloud.reason}"
    raw = f" from {n_raw} raw" if n_raw is not None else ""
    return f"capture {cloud.capture_id}: {len(cloud.points)} points{raw} at t={cloud.time:.3f} s"


def _poll_capture_request(source, context, state) -> EventStatus:
    """Both sources: remember the capture-request counter, and capture when it increased. A poll that
    changes nothing says so (Drake then leaves the state, and what depends on it, untouched)."""
    if not source._request_port.HasValue(context):
        return EventStatus.DidNothing()
    req = int(source._request_port.Eval(context))
    last = context.get_abstract_state(int(source._last_request_state)).get_value()
    if req == last:
        return EventStatus.DidNothing()
    state.get_mutable_abstract_state(int(source._last_request_state)).set_value(req)
    if request_increased(last, req):
        source._capture(context, state)
    return EventStatus.Succeeded()


class PointCloudSource(LeafSystem):
    """Turns the camera's raw point cloud into the preprocessed Cloud (same code as the generator).

    .. pydrake_system::

        name: PointCloudSource
        input_ports:
        - point_cloud
        - X_WC
        - capture_request
        output_ports:
        - cloud
        - status

    * ``point_cloud``: abstract ``pydrake.perception.PointCloud`` in the camera frame C (the station's
      ``camera.point_cloud``), metres; missing returns may be NaN/inf.
    * ``X_WC``: abstract RigidTransform, camera pose in W (the station's ``camera.X_WC``); when not
      connected, ``default_X_WC`` is used.
    * ``capture_request``: abstract int counter; a capture happens when it increases (checked every
      ``poll_period_s``). Unconnected: no triggered captures.
    * ``cloud``: abstract :class:`Cloud` of the latest capture (``capture_id`` counts from 0).
    * ``status``: abstract str.

    Args:
        config: PreprocessConfig.
        period_s: if > 0, also capture every ``period_s`` seconds (first at t = 0).
        poll_period_s: how often the capture request is checked, s.
        default_X_WC: the camera pose used when ``X_WC`` is not connected.
    """

    def __init__(self, config: PreprocessConfig | None = None, *, period_s: float = 0.0,
                 poll_period_s: float = 0.01, default_X_WC: RigidTransform | None = None):
        super().__init__()
        self._config = config or PreprocessConfig()
        self._default_X_WC = default_X_WC or RigidTransform()
        self._point_cloud_port = self.DeclareAbstractInputPort(
            "point_cloud", AbstractValue.Make(PointCloud()))
        self._X_WC_port = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        self._request_port = self.DeclareAbstractInputPort("capture_request", AbstractValue.Make(0))
        self._cloud_state = self.DeclareAbstractState(AbstractValue.Make(Cloud()))
        self._status_state = self.DeclareAbstractState(AbstractValue.Make("waiting for a capture request"))
        # last seen request counter, and the number of captures made so far
        self._last_request_state = self.DeclareAbstractState(AbstractValue.Make(-1))
        self._n_captures_state = self.DeclareAbstractState(AbstractValue.Make(0))
        self.DeclareStateOutputPort("cloud", self._cloud_state)
        self.DeclareStateOutputPort("status", self._status_state)
        if poll_period_s <= 0:
            raise ValueError(f"poll_period_s must be > 0, got {poll_period_s}")
        self.DeclarePeriodicUnrestrictedUpdateEvent(poll_period_s, 0.0, self._on_poll)
        if period_s > 0:
            self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._on_period)
        self.DeclareForcedUnrestrictedUpdateEvent(self._on_forced)

    # -- events -------------------------------------------------------------------------------

    def _X_WC(self, context) -> RigidTransform:
        if self._X_WC_port.HasValue(context):
            return self._X_WC_port.Eval(context)
        return self._default_X_WC

    def _capture(self, context, state):
        n = context.get_abstract_state(int(self._n_captures_state)).get_value()
        if not self._point_cloud_port.HasValue(context):
            cloud = Cloud(time=context.get_time(), capture_id=n,
                          reason="point_cloud input is not connected")
            n_raw = None
        else:
            pc = self._point_cloud_port.Eval(context)
            xyz = pc.xyzs().T if pc.size() > 0 else np.zeros((0, 3))
            n_raw = len(xyz)
            cloud = cloud_from_points(xyz, self._X_WC(context), self._config, time=context.get_time(),
                                      capture_id=n)
        state.get_mutable_abstract_state(int(self._cloud_state)).set_value(cloud)
        state.get_mutable_abstract_state(int(self._status_state)).set_value(_cloud_status(cloud, n_raw))
        state.get_mutable_abstract_state(int(self._n_captures_state)).set_value(n + 1)

    def _on_poll(self, context, state):
        return _poll_capture_request(self, context, state)

    def _on_period(self, context, state):
        self._capture(context, state)

    def _on_forced(self, context, state):
        """A forced update (tests, tools) captures once."""
        self._capture(context, state)


def read_cloud_file(path: Path | str, units: str = "m") -> tuple[np.ndarray, np.ndarray | None, dict]:
    """Points (N, 3) m of a PLY/PCD cloud or a sample .npz; labels where the file has them.

    Returns (points, labels or None, extra) where extra holds X_WC (4x4) for sample files.

    Raises:
        ValueError: one line naming the file (unreadable, empty, NaN, unknown extension).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    if suffix == ".npz":
        from lapclip.systems.pointcloud.samples import load_sample
        d = load_sample(path)
        return d["points"].astype(np.float64), d["labels"], {"X_WC": d["X_WC"]}
    if suffix not in (".ply", ".pcd"):
        raise ValueError(f"{path}: unknown cloud format {suffix!r} (use .ply, .pcd or a sample .npz)")
    import open3d as o3d
    pcd = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    pts = np.asarray(pcd.points, np.float64)
    if len(pts) == 0:
        raise ValueError(f"{path}: cloud is empty or unreadable")
    if not np.all(np.isfinite(pts)):
        bad = int((~np.all(np.isfinite(pts), axis=1)).sum())
        raise ValueError(f"{path}: {bad} of {len(pts)} points are NaN or inf")
    scale = {"m": 1.0, "mm": 1e-3}.get(units)
    if scale is None:
        raise ValueError(f"units must be 'm' or 'mm', got {units!r}")
    return pts * scale, None, {}


class FileCloudSource(LeafSystem):
    """Emits clouds read from files (PLY/PCD in C, or sample .npz), one per capture request.

    For replay and for hardware without a camera driver. Each capture takes the next file (cycling
    when ``loop``); PLY/PCD clouds are preprocessed like the live camera's, sample files (already
    preprocessed) are emitted as stored, with their labels and X_WC.

    .. pydrake_system::

        name: FileCloudSource
        input_ports:
        - capture_request
        output_ports:
        - cloud
        - status

    Args:
        paths: files, in capture order.
        config: PreprocessConfig for PLY/PCD files.
        X_WC: camera pose for PLY/PCD files (sample files carry their own).
        units: "m" or "mm" for PLY/PCD files.
        period_s: if > 0, also capture every period_s seconds.
        poll_period_s: how often ``capture_request`` (abstract int counter) is checked, s.
        loop: start again at the first file after the last.
    """

    def __init__(self, paths, config: PreprocessConfig | None = None, *,
                 X_WC: RigidTransform | None = None, units: str = "m", period_s: float = 0.0,
                 poll_period_s: float = 0.01, loop: bool = False):
        super().__init__()
        self._paths = [Path(p) for p in paths]
        self._config = config or PreprocessConfig()
        self._X_WC = X_WC or RigidTransform()
        self._units = units
        self._loop = loop
        self._request_port = self.DeclareAbstractInputPort("capture_request", AbstractValue.Make(0))
        self._cloud_state = self.DeclareAbstractState(AbstractValue.Make(Cloud()))
        self._status_state = self.DeclareAbstractState(AbstractValue.Make(
            f"waiting for a capture request ({len(self._paths)} files)"))
        self._last_request_state = self.DeclareAbstractState(AbstractValue.Make(-1))
        self._n_captures_state = self.DeclareAbstractState(AbstractValue.Make(0))
        self.DeclareStateOutputPort("cloud", self._cloud_state)
        self.DeclareStateOutputPort("status", self._status_state)
        self.DeclarePeriodicUnrestrictedUpdateEvent(poll_period_s, 0.0, self._on_poll)
        if period_s > 0:
            self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._on_forced)
        self.DeclareForcedUnrestrictedUpdateEvent(self._on_forced)

    def load(self, index: int, time: float = 0.0) -> tuple[Cloud, str]:
        """The Cloud of capture ``index`` and a status line (pure; used by the update event)."""
        if not self._paths:
            return Cloud(time=time, capture_id=index, reason="no files to replay"), "no files to replay"
        if index >= len(self._paths) and not self._loop:
            c = Cloud(time=time, capture_id=index, reason=f"all {len(self._paths)} files replayed")
            return c, f"capture {index}: {c.reason}"
        path = self._paths[index % len(self._paths)]
        try:
            pts, labels, extra = read_cloud_file(path, self._units)
        except ValueError as e:
            c = Cloud(time=time, capture_id=index, reason=str(e))
            return c, f"capture {index}: {e}"
        if "X_WC" in extra:
            X_WC = RigidTransform(np.asarray(extra["X_WC"]))
            c = Cloud(points=pts.astype(np.float32), X_WC=X_WC, time=time, labels=labels,
                      capture_id=index, reason="" if len(pts) else f"{path}: no points")
        else:
            c = cloud_from_points(pts, self._X_WC, self._config, time=time, capture_id=index)
        return c, f"{_cloud_status(c)} ({path.name})"

    def _capture(self, context, state):
        n = context.get_abstract_state(int(self._n_captures_state)).get_value()
        cloud, status = self.load(n, context.get_time())
        state.get_mutable_abstract_state(int(self._cloud_state)).set_value(cloud)
        state.get_mutable_abstract_state(int(self._status_state)).set_value(status)
        state.get_mutable_abstract_state(int(self._n_captures_state)).set_value(n + 1)

    def _on_poll(self, context, state):
        return _poll_capture_request(self, context, state)

    def _on_forced(self, context, state):
        self._capture(context, state)
