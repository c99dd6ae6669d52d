"""Configuration dataclasses of the point-cloud stage (camera, noise, preprocessing).

All fields are plain (float, int, str, bool, list[float], nested dataclasses) so that
``pydrake.common.yaml.yaml_load_typed`` can load them; the Scenario nests ``CameraConfig`` as
``Scenario.camera`` and ``PreprocessConfig`` as ``Scenario.preprocess``. SI units throughout.
"""


from dataclasses import dataclass, field


@dataclass
class NoiseConfig:
    """Zivid-like sensor imperfections applied to a rendered depth image (see noise.py)."""

    # Apply the noise model at all (False: ideal depth).
    enabled: bool = True
    # Standard deviation of the range error along each pixel's ray, m (Zivid One+ M: < 0.1 mm).
    depth_sigma: float = 1.0e-4
    # Missing returns where the angle between the surface normal and the ray exceeds this, degrees.
    grazing_angle_deg: float = 78.0
    # Mean number of specular spots (dropped blobs) per image (Poisson); spots sit where the
    # surface faces the camera (normal within specular_angle_deg of the ray).
    specular_spots_mean: float = 4.0
    # Surfaces whose normal is within this angle of the ray can show a specular spot, degrees.
    specular_angle_deg: float = 12.0
    # Specular spot radius range, metres on the surface (converted to pixels per spot).
    specular_radius_min: float = 0.002
    specular_radius_max: float = 0.006
    # Fraction of valid pixels that become outliers (flying pixels).
    outlier_fraction: float = 1.0e-3
    # Outliers move along their ray by up to this distance (uniform, either sign), m.
    outlier_max_offset: float = 0.05


@dataclass
class CalibrationErrorConfig:
    """A systematic error of the camera calibration, for simulation: the X_WC the pipeline is given
    differs from the pose that renders by this much (the seed paper's stated limitation: an offset of
    the camera-to-robot transform moves every target by it). position_m: added to the believed
    position, in W, m; rpy_deg: a rotation of the believed orientation about C's own axes, deg.
    The real bench has its own error: there the field is ignored (the hardware station says so)."""

    position_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass
class CameraConfig:
    """A pinhole depth camera (Drake RgbdSensor convention for frame C: +z forward, +x right, +y down).

    Defaults are the bench's Zivid One+ M-class camera (bench layout), in the world frame W.
    """

    # Image width and height, pixels (full sensor resolution).
    width: int = 1920
    height: int = 1200
    # Focal lengths and principal point, pixels (at full resolution).
    fx: float = 2750.0
    fy: float = 2750.0
    cx: float = 959.5
    cy: float = 599.5
    # Valid depth range, m; returns outside it are missing.
    depth_min: float = 0.3
    depth_max: float = 2.0
    # Rendering resolution as a fraction of (width, height); the intrinsics are scaled with it.
    # 1.0 renders the full sensor; 0.5 keeps ~1 mm pixel footprint at 1.3 m, still far finer than the
    # 3 mm voxel grid of the preprocessing.
    render_scale: float = 1.0
    # Camera position and look-at point in W, m (up is +z of W).
    position: list[float] = field(default_factory=lambda: [1.50, 0.25, 0.95])
    look_at: list[float] = field(default_factory=lambda: [0.60, 0.0, 0.04])
    # A calibrated orientation of C in W instead of the look-at (roll, pitch, yaw, degrees, Drake's
    # RollPitchYaw), e.g. from `lapclip calibrate`; empty: use look_at.
    rpy_deg: list[float] = field(default_factory=list)
    # Sensor imperfections.
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    # Simulation only: the calibration the pipeline believes is off by this much (zero: exact).
    calibration_error: CalibrationErrorConfig = field(default_factory=CalibrationErrorConfig)


@dataclass
class PreprocessConfig:
    """The paper's preprocessing (docs/reference/seed-code.md "Preprocessing"), in metres."""

    # Frame of the crop box: "W" (world) or "C" (camera).
    crop_frame: str = "W"
    # Axis-aligned crop box (min corner, max corner), m, in crop_frame. The default holds the
    # phantom on the bench (P at W (0.55, 0, 0)) and a margin of table below it.
    crop_min: list[float] = field(default_factory=lambda: [0.30, -0.25, -0.03])
    crop_max: list[float] = field(default_factory=lambda: [0.80, 0.25, 0.25])
    # Pre-voxel size, m (an integer fraction of voxel_size, or 0): the cropped cloud is first reduced
    # to one mean point per pre-voxel, with counts, so that outlier removal and RANSAC run on
    # thousands of points, not millions; 0 runs them on the raw points (the reference order, slow).
    prevoxel_size: float = 0.003
    # Statistical outlier removal: neighbours and standard-deviation ratio (open3d); 0 neighbours disables.
    outlier_neighbors: int = 50
    outlier_std_ratio: float = 2.0
    # Neighbours of the outlier removal when it runs on pre-voxels (prevoxel_size > 0): 50 neighbours
    # of 3 mm voxels span ~12 mm and strip thin vessels, while 12 pre-voxels cover about the surface
    # patch that 50 raw Zivid points cover; measured: all vessel voxels kept, ~88 % of outlier voxels
    # removed (50 raw-point neighbours: 100 %).
    outlier_neighbors_prevoxel: int = 12
    # With pre-voxels: also drop flying-pixel pre-voxels, which hold at most isolated_max_points raw
    # points and have no occupied neighbour (of 26) or (isolated_ratio > 0) fewer than isolated_ratio
    # times the points of their fullest neighbour (isolated_max_points 0 disables). The ratio test
    # removes more flying pixels at 1920x1200 but also thin-vessel voxels at 480x300: off by default.
    isolated_max_points: int = 2
    isolated_ratio: float = 0.0
    # RANSAC plane (table) removal: removal distance (m), points per hypothesis, iterations (reference
    # values: 0.01 m, 10, 1000); remove_plane False skips it.
    remove_plane: bool = True
    plane_distance: float = 0.01
    # RANSAC inlier band used to *fit* the plane, m (tight: the camera is precise and the table flat);
    # points within plane_distance of the fitted plane are then removed.
    plane_fit_distance: float = 0.002
    plane_ransac_n: int = 10
    plane_iterations: int = 1000
    # A plane is removed only if its normal is within this angle of W's +z (the table), degrees, and it
    # holds at least plane_min_fraction of the points; otherwise nothing is removed.
    plane_max_tilt_deg: float = 25.0
    plane_min_fraction: float = 0.05
    # ... and only if the plane's height in W lies in [plane_height_min, plane_height_max], m (the
    # table top is z = 0 of W; a flat organ top is higher). Equal values disable the check.
    plane_height_min: float = -0.02
    plane_height_max: float = 0.015
    # RANSAC runs on a seeded random subset of at most this many points (0: all points); the
    # inliers are then found among all points by their distance to the plane.
    plane_sample_points: int = 1500
    # Seed of open3d's RNG and of the subset for RANSAC (determinism).
    seed: int = 0
    # Final voxel grid, m (mean position, majority label with ties to the lower id).
    voxel_size: float = 0.003
