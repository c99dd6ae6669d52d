"""The bench cameras as diagram sources of ``camera.point_cloud`` (camera frame C, metres).

- ``NewestCloudFile``: the newest PLY/PCD file (or a ``lapclip generate`` sample .npz, a stand-in capture
  for runs against a robot simulator) in a folder, e.g. where the Zivid tool exports captures.
- ``ZividCamera``: captures with a Zivid camera on request (the optional ``zivid`` package).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import LeafSystem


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
