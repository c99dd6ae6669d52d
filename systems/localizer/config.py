"""Configuration of the spline localizer (nested in the Scenario as ``Scenario.localizer``).

All fields are SI (metres, radians, seconds). Load with ``pydrake.common.yaml.yaml_load_typed``.
"""

from dataclasses import dataclass, field


@dataclass
class SkeletonConfig:
    """Laplacian-based contraction (Cao et al. 2010) and skeleton node sampling."""

    # Neighbours per point of the kNN graph that defines the point-cloud Laplacian (6: least end
    # shrinkage on the sparse ~50-point phantom regions; 8-12 shorten and bend them more).
    knn: int = 6
    # Initial Laplacian (contraction) weight W_L (dimensionless: the Laplacian is row-normalised).
    laplacian_weight_init: float = 1.0
    # Factor s_L by which W_L grows per iteration (Cao et al. use 2-3).
    laplacian_weight_growth: float = 2.5
    # Upper bound of W_L.
    laplacian_weight_max: float = 2048.0
    # Upper bound of the attraction weights W_H (initially 1).
    attraction_weight_max: float = 1.0e4
    # Most contraction iterations.
    max_iterations: int = 10
    # Stop when the mean local thickness fell below this fraction of its initial value.
    thickness_ratio_stop: float = 0.05
    # Spacing of the skeleton nodes along the contracted curve (binning by arc length), metres.
    node_spacing_m: float = 0.003
    # Skeleton node positions: "contracted" (bin means of the contracted points) or "points" (bin means of
    # the original points, binned by their skeleton arc length).
    node_source: str = "contracted"
    # Points farther than this from every other point's component are dropped as outliers, metres.
    component_gap_m: float = 0.015
    # A region shorter than this along its curve is a blob, not a vessel, metres.
    min_length_m: float = 0.010
    # A region whose principal spread ratio (std along the first / second principal axis) is below this is
    # a blob, not a vessel (a half circle arc has 2.3, a straight 60 mm tube about 10).
    min_aspect: float = 1.5


@dataclass
class LocalizerConfig:
    """Spline localizer settings (docs/architecture.md)."""

    # A target region with fewer segmented points gets no spline (paper: 15).
    min_points: int = 15
    # Region points farther than outlier_m from the surface spline are left out and the skeleton and
    # spline made again, up to outlier_refits times (until none is that far), metres; 0 = off. 5 mm = two
    # radii of the phantom's tubes: a tube's visible points lie within about one radius of its surface
    # skeleton. Chosen on the validation sets (rodlet seed 51, four fine-tuned networks; our phantoms seed
    # 51, ptnet_phantom.pt and a fine-tuned one; never a test set): one refit lifted the fine-tuned
    # networks' success by 3 to 11 points (4 mm: about the same, 7 mm: less), four by up to 8 more;
    # ptnet_phantom.pt's 100 % (region decoding) unchanged. It helps where the stray points lie beside the
    # vessel; a long side branch that the first skeleton followed is not undone (the refit then drops
    # vessel points; outlier_max_fraction bounds that).
    outlier_m: float = 0.005
    outlier_refits: int = 4
    # No refit that would leave out more than this fraction of the region's points in all: then the first
    # spline itself is off (e.g. it followed a side branch) and is kept.
    outlier_max_fraction: float = 0.3
    # Spline smoothing per skeleton node, m^2: splprep's bound on the sum of squared residuals is
    # s_total = n_nodes * smoothing_per_point_m2, so the setting is an RMS bound sqrt(.) per node
    # whatever the node count. 1e-7 m^2 = (0.32 mm)^2. The paper's totals map to 5e-4 / 15 = 3.3e-5 m^2
    # (5.8 mm RMS, references) and 2e-5 / 15 = 1.3e-6 m^2 (1.15 mm RMS, predictions) for its 15 nodes.
    smoothing_per_point_m2: float = 1.0e-7
    # Arc-length fractions of the three targets per vessel, from the gallbladder neck.
    fractions: list[float] = field(default_factory=lambda: [0.35, 0.5, 0.65])
    # Surface-to-centreline correction: "tube" (fit a tube of radius vessel_radius_m to the points:
    # offsets along the viewing ray and across it, polynomials along the vessel), "view" (one shift
    # along the viewing ray, fitted from the points and the radius), "view_fixed" (shift by
    # 2/pi * radius, the centroid of a visible half circle), or "none".
    surface_correction: str = "tube"
    # Degree of the along-vessel polynomials of the "tube" correction's offsets.
    tube_degree: int = 3
    # Huber threshold of the tube fit's radial residuals, metres (flying pixels, other outliers).
    tube_huber_m: float = 0.0005
    # Vessel radius assumed for the correction, metres (5 mm tubes of the phantom).
    vessel_radius_m: float = 0.0025
    # Unit vector in W along the vessels' course, from the gallbladder neck towards the common bile duct.
    course_W: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.0])
    # Trocar (RCM) point in W, metres: the clip shaft passes through it (the Sim bench; the procedure
    # diagram always sets it from scenario.trocar).
    p_WR: list[float] = field(default_factory=lambda: [0.64, 0.0, 0.24])
    # A target whose shaft-to-vessel angle is below this is flagged (too little room to clip), rad (45 deg).
    min_clip_angle_rad: float = 0.7853981633974483
    # Period of the update event that checks for a new capture, seconds.
    update_period_s: float = 0.02
    # Skeletonization settings.
    skeleton: SkeletonConfig = field(default_factory=SkeletonConfig)
