"""The views of ``lapclip generate``: cameras, random camera and scene poses, families and recipes.

Every function that draws takes the sample's generator (:func:`sample_rng`) and draws in a fixed order,
so a sample depends on (dataset seed, index) only. Poses follow docs/architecture.md "Frames and units"
(``X_WC`` the camera in the world, C as Drake's RgbdSensor; ``X_WP`` the phantom frame on the table), in
metres and radians (angle ranges are written in degrees where they are read). The dataset writer is
generate.py.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from lapclip.systems.geometry import look_at_pose
from lapclip.systems.pointcloud.camera import camera_pose
from lapclip.systems.pointcloud.config import CameraConfig
from lapclip.systems.types import BACKGROUND, CLASS_RENDER_LABEL_OFFSET

# Bench layout: the phantom frame P in W, m.
X_WP_BENCH = RigidTransform([0.55, 0.0, 0.0])
# Phantom families (kind phantom): the procedural builder, the same builder with the wide recipe's
# anatomy at the bench (builder.phantom_wide_config), the independent rodlet, tray and catenary recipes,
# and the phantom grammar with its drawn cameras (families.py).
FAMILIES = ("procedural", "wide", "rodlet", "tray", "catenary", "grammar")
# Synthetic recipes: the wide one (version 3 default) and version 2's narrow one.
RECIPES = ("wide", "narrow")


def synthetic_camera() -> CameraConfig:
    """Zivid intrinsics at quarter resolution, a near depth range for the 0.3-0.4 m views."""
    return CameraConfig(render_scale=0.25, depth_min=0.1, depth_max=1.0)


def phantom_camera() -> CameraConfig:
    """The bench camera (CameraConfig defaults) at half resolution."""
    return CameraConfig(render_scale=0.5)


def sample_rng(seed: int, index: int) -> np.random.Generator:
    """The generator every random choice of sample ``index`` of dataset ``seed`` is drawn from."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def orbit_pose(rng: np.random.Generator, p_Wcentre: np.ndarray, incline_deg, distance_m,
                jitter_m: float) -> RigidTransform:
    """X_WC on the sphere about ``p_Wcentre``: incline above the table, distance and azimuth
    U[-180, 180] deg drawn in that order, looking at the centre jittered by U[-jitter, jitter] per axis."""
    inc = np.radians(rng.uniform(*incline_deg))
    dist = rng.uniform(*distance_m)
    az = np.radians(rng.uniform(-180.0, 180.0))
    look = np.asarray(p_Wcentre, float) + rng.uniform(-jitter_m, jitter_m, 3)
    p = look + dist * np.array([np.cos(inc) * np.cos(az), np.cos(inc) * np.sin(az), np.sin(inc)])
    return look_at_pose(p, look)


def synthetic_camera_pose(rng: np.random.Generator, p_Wcentre: np.ndarray) -> RigidTransform:
    """The paper's synthetic view: incline U[30, 70] deg, distance U[0.30, 0.40] m, any azimuth,
    look-at jitter U[-5, 5] mm per axis."""
    return orbit_pose(rng, p_Wcentre, (30.0, 70.0), (0.30, 0.40), 0.005)


def bench_like_camera_pose(rng: np.random.Generator, p_Wcentre: np.ndarray) -> RigidTransform:
    """A view like the bench camera's from any side: incline U[25, 55] deg, distance U[0.9, 1.6] m,
    azimuth U[-180, 180] deg, look-at jitter U[-10, 10] mm per axis."""
    return orbit_pose(rng, p_Wcentre, (25.0, 55.0), (0.9, 1.6), 0.01)


def synthetic_scene_pose(rng: np.random.Generator) -> RigidTransform:
    """X_WP of a wide synthetic scene: P turned about the table normal by U[-180, 180] deg, tilted by
    U[-10, 10] deg about its x and y axes, shifted by U[-20, 20] mm in the table plane."""
    yaw = rng.uniform(-np.pi, np.pi)
    tilt = np.radians(rng.uniform(-10.0, 10.0, 2))
    R = RotationMatrix.MakeZRotation(yaw) @ RotationMatrix.MakeXRotation(tilt[0]) \
        @ RotationMatrix.MakeYRotation(tilt[1])
    return RigidTransform(R, X_WP_BENCH.translation() + np.r_[rng.uniform(-0.02, 0.02, 2), 0.0])


def bench_camera_pose(rng: np.random.Generator, camera: CameraConfig, position_jitter: float = 0.005,
                      angle_jitter_deg: float = 0.5) -> RigidTransform:
    """The fixed bench camera's X_WC with U[-5, 5] mm position and U[-0.5, 0.5] deg rotation jitter."""
    X = camera_pose(camera)
    dR = RotationMatrix(RollPitchYaw(np.radians(rng.uniform(-angle_jitter_deg, angle_jitter_deg, 3))))
    return RigidTransform(X.rotation() @ dR, X.translation() + rng.uniform(-position_jitter,
                                                                           position_jitter, 3))


def check_family_recipe(kind: str, family: str, recipe: str) -> None:
    """ValueError (one line) for an unknown family/recipe or a family given for synthetic data."""
    if family not in FAMILIES:
        raise ValueError(f"--family must be one of {', '.join(FAMILIES)}, got {family!r}")
    if recipe not in RECIPES:
        raise ValueError(f"--recipe must be one of {', '.join(RECIPES)}, got {recipe!r}")
    if family != "procedural" and kind != "phantom":
        raise ValueError("--family is for --kind phantom only (synthetic scenes have their own recipe)")


def add_table(scene_graph):
    """The table top (z = 0 of W) as a background box."""
    from pydrake.geometry import Box, GeometryInstance, PerceptionProperties, RenderLabel
    src = scene_graph.RegisterSource("lapclip_generate_table")
    gi = GeometryInstance(RigidTransform([0.55, 0.0, -0.01]), Box(1.2, 1.0, 0.02), "table")
    props = PerceptionProperties()
    props.AddProperty("label", "id", RenderLabel(CLASS_RENDER_LABEL_OFFSET + BACKGROUND))
    gi.set_perception_properties(props)
    scene_graph.RegisterAnchoredGeometry(src, gi)
