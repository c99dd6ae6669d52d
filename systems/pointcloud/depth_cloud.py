"""The simulated camera's last step: a depth image back-projected into a noisy PointCloud (camera frame C)."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import CameraInfo, ImageDepth32F

from lapclip.systems.pointcloud.noise import apply_depth_noise


class NoisyDepthToCloud(LeafSystem):
    """Back-projects a depth image into a PointCloud in the camera frame, with Zivid-like noise.

    .. pydrake_system::

        name: NoisyDepthToCloud
        input_ports:
        - depth_image
        output_ports:
        - point_cloud

    The noise is seeded by (seed, the context's time in ms), so a capture is reproducible.
    """

    def __init__(self, camera_info: CameraInfo, noise_config, seed: int = 0):
        super().__init__()
        self._K = np.array([[camera_info.focal_x(), 0, camera_info.center_x()],
                            [0, camera_info.focal_y(), camera_info.center_y()], [0, 0, 1.0]])
        self._noise = noise_config
        self._seed = int(seed)
        self._depth_port = self.DeclareAbstractInputPort(
            "depth_image", AbstractValue.Make(ImageDepth32F(camera_info.width(), camera_info.height())))
        self.DeclareAbstractOutputPort("point_cloud", lambda: AbstractValue.Make(PointCloud(0)),
                                       self._calc_cloud)

    def _calc_cloud(self, context, output):
        from lapclip.systems.pointcloud.camera import depth_to_points

        depth = np.array(self._depth_port.Eval(context).data, copy=True)[..., 0]
        rng = np.random.default_rng([self._seed, int(round(context.get_time() * 1000))])
        noisy = apply_depth_noise(depth, self._K, self._noise, rng)
        points, _ = depth_to_points(noisy, self._K)
        cloud = PointCloud(len(points), Fields(BaseField.kXYZs))
        cloud.mutable_xyzs()[:] = points.T
        output.set_value(cloud)
