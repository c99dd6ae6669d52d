"""The 3D cameras of the phantom grammar: several sensor classes, seen from anywhere on a hemisphere.

A view is a sensor profile (resolution, focal length, its working distances, range noise growing with
distance as ``sigma(z) = sigma_1m * z^power``, flying pixels, specular drop-outs, grazing-angle limit), a
camera on the hemisphere above the scene's centre at 0.3-1.6 m (area-uniform elevation from 20 deg,
any azimuth), looking at the centre with a jitter, and any roll about its optical axis. The profiles
stand for classes of cameras (structured light, active stereo, time of flight); their figures are typical
data-sheet orders of magnitude, not any one product. Frames as docs/architecture.md (C: Drake's RgbdSensor
convention), metres and radians.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.systems.geometry import look_at_pose
from lapclip.systems.pointcloud.config import CameraConfig, NoiseConfig

DISTANCE_RANGE = (0.3, 1.6)
MIN_ELEVATION_DEG = 20.0


@dataclass(frozen=True)
class SensorProfile:
    name: str
    width: int
    height: int
    fx: float
    render_scale: float            # rendered fraction of the resolution (keeps a render near 1000 px wide)
    distance: tuple[float, float]  # working distances, m (within DISTANCE_RANGE)
    sigma_1m: tuple[float, float]  # range noise at 1 m, m
    power: float                   # noise growth with distance
    outliers: tuple[float, float]  # flying-pixel fraction
    specular_mean: float
    grazing_deg: float


PROFILES = (
    SensorProfile("structured_light_hd", 1920, 1200, 2750.0, 0.5, (0.3, 1.6), (5e-5, 2e-4), 1.0,
                  (2e-4, 2e-3), 4.0, 78.0),
    SensorProfile("structured_light_wide", 2064, 1544, 2200.0, 0.45, (0.4, 1.6), (1e-4, 4e-4), 1.5,
                  (5e-4, 3e-3), 3.0, 75.0),
    SensorProfile("active_stereo", 1280, 720, 640.0, 0.75, (0.3, 1.0), (4e-4, 1.2e-3), 2.0,
                  (1e-3, 5e-3), 1.0, 70.0),
    SensorProfile("time_of_flight", 640, 576, 504.0, 1.0, (0.5, 1.2), (5e-4, 1.2e-3), 1.0,
                  (3e-3, 1e-2), 0.5, 72.0),
)


@dataclass
class View:
    profile: str
    camera: CameraConfig
    X_WC: RigidTransform
    distance: float
    elevation: float
    roll: float


def profile_camera(profile: SensorProfile, noise: NoiseConfig | None = None) -> CameraConfig:
    """The CameraConfig of a profile (principal point at the centre, depth 0.15-2.0 m)."""
    return CameraConfig(width=profile.width, height=profile.height, fx=profile.fx, fy=profile.fx,
                        cx=0.5 * profile.width - 0.5, cy=0.5 * profile.height - 0.5, depth_min=0.15,
                        depth_max=2.0, render_scale=profile.render_scale, noise=noise or NoiseConfig())


def draw_view(rng: np.random.Generator, p_Wcentre: np.ndarray) -> View:
    """One view of the scene around ``p_Wcentre`` (W, m): profile, distance, direction, jitter, roll and
    noise drawn in that order."""
    profile = PROFILES[int(rng.integers(len(PROFILES)))]
    dist = rng.uniform(*profile.distance)
    sin_el = rng.uniform(np.sin(np.radians(MIN_ELEVATION_DEG)), 1.0)
    el = float(np.arcsin(sin_el))
    az = rng.uniform(-np.pi, np.pi)
    look = np.asarray(p_Wcentre, float) + rng.uniform(-0.01, 0.01, 3)
    p = look + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    roll = rng.uniform(-np.pi, np.pi)
    X = look_at_pose(p, look, up_W=(np.cos(az), np.sin(az), 0.0) if el > np.radians(89.0) else (0.0, 0.0, 1.0))
    X = RigidTransform(X.rotation() @ RotationMatrix.MakeZRotation(roll), X.translation())
    sigma = rng.uniform(*profile.sigma_1m) * dist ** profile.power
    noise = dataclasses.replace(NoiseConfig(), depth_sigma=float(sigma),
                                outlier_fraction=float(rng.uniform(*profile.outliers)),
                                specular_spots_mean=profile.specular_mean, grazing_angle_deg=profile.grazing_deg)
    return View(profile.name, profile_camera(profile, noise), X, float(dist), el, float(roll))
