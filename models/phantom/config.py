"""Configuration of the procedural phantom builder (loadable with pydrake's yaml_load_typed).

Lengths in metres, angles in degrees only where the reference draws them in degrees (the neck pose
ranges, kept in the reference's own units so they can be compared line by line with
docs/reference/seed-code.md "Synthetic scene randomization"); they are converted to radians on use.
"""


from dataclasses import dataclass, field


@dataclass
class PhantomBuilderConfig:
    # Vessel diameter range for kind "synthetic" (the paper's Blender set: U[2, 4] mm), m.
    synthetic_diameter: list[float] = field(default_factory=lambda: [0.002, 0.004])
    # Vessel diameter for kind "phantom" (the phantom's 5 mm silicone tubes), m.
    phantom_diameter: float = 0.005
    # Straight-line reach of a vessel along +x of P from its start, uniform range, m (the curve is
    # longer; accepted centreline lengths are vessel_length_limits).
    vessel_reach: list[float] = field(default_factory=lambda: [0.085, 0.105])
    # Accepted centreline arc length range, m (well over the 60 mm target region).
    vessel_length_limits: list[float] = field(default_factory=lambda: [0.080, 0.125])
    # Height of a vessel's far (common-bile-duct) end above the table, uniform range, m.
    vessel_end_height: list[float] = field(default_factory=lambda: [0.024, 0.036])
    # Lateral spread of a vessel's far end from the x axis of P (duct on one side, artery on the
    # other), uniform range, m.
    vessel_end_spread: list[float] = field(default_factory=lambda: [0.022, 0.042])
    # Side of P's xz plane (sign of y) towards which the duct's far end spreads; the artery takes the
    # other side. The phantom of the paper and real anatomy keep the two in one arrangement (in Calot's
    # triangle the artery runs cranial to the duct), so the default fixes it: +1, the duct towards +y.
    # 0 draws the side per phantom by a coin (builder version 1). With the coin, the two 5 mm phantom
    # tubes differ only in where they leave the gallbladder (the artery 9 mm further up the body, often
    # hidden), and even rules on the ground-truth geometry told duct from artery in only about 90 % of
    # the held-out clouds: the network confused them (target artery -> target duct 42 % of points).
    duct_side: float = 1.0
    # Gallbladder neck position in P (docs/architecture.md: about (0, 0, 0.05)), m.
    neck_p_P: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.05])
    # Reference neck-pose ranges, degrees: z ~ U[0, 90]; x ~ U[-10, 10] + (z / 90) U[-70, 70];
    # y ~ U[-60, 60].
    neck_z_deg: list[float] = field(default_factory=lambda: [0.0, 90.0])
    neck_x_deg: list[float] = field(default_factory=lambda: [-10.0, 10.0])
    neck_x_extra_deg: list[float] = field(default_factory=lambda: [-70.0, 70.0])
    neck_y_deg: list[float] = field(default_factory=lambda: [-60.0, 60.0])
    # Number of fat blobs, inclusive integer range.
    fat_count: list[int] = field(default_factory=lambda: [2, 5])
    # Number of already placed clips, inclusive integer range (build_phantom's n_clips overrides).
    clip_count: list[int] = field(default_factory=lambda: [0, 5])
    # Arc-length fractions of the three clips per vessel, from the neck (the localizer's defaults).
    clip_fractions: list[float] = field(default_factory=lambda: [0.35, 0.5, 0.65])
    # Trocar (RCM) point in P (bench layout: p_WR - p_WP), m. The ring is centred on it and placed
    # clips face it.
    trocar_p_P: list[float] = field(default_factory=lambda: [0.09, 0.0, 0.24])
    # RCM ring torus radii (major, minor), m.
    ring_radii: list[float] = field(default_factory=lambda: [0.035, 0.006])
    # Kinds that get the RCM ring (a bench item of the phantom set-up).
    ring_kinds: list[str] = field(default_factory=lambda: ["phantom"])
    # Add the grasper holding the gallbladder neck.
    grasper: bool = True
    # Bench camera position in P (bench layout: W (1.50, 0.25, 0.95) - p_WP), m. For kind phantom
    # the target regions must also be unoccluded by fat seen from here.
    bench_camera_p_P: list[float] = field(default_factory=lambda: [0.95, 0.25, 0.95])
    # Sub-seed attempts before build_phantom gives up with an error.
    max_attempts: int = 25
    # --- Variation ranges used by the wide synthetic recipe (synthetic_wide_config()); the defaults
    # keep every draw of a seed exactly as in builder version 2 (a range of equal ends draws nothing).
    # Smallest wall-to-wall gap between the two vessels beyond their first 12 mm, m.
    min_vessel_gap: float = 0.002
    # Probability that the artery runs roughly parallel to the duct (its far end 4-20 mm from the
    # duct's far end, on its own side) instead of diverging to the other side.
    parallel_prob: float = 0.0
    # Gallbladder length and equatorial radius, uniform ranges, m.
    gallbladder_length: list[float] = field(default_factory=lambda: [0.08, 0.10])
    gallbladder_radius: list[float] = field(default_factory=lambda: [0.020, 0.026])
    # Scale of the liver's semi-axes, uniform range (1 = builder version 2).
    liver_scale: list[float] = field(default_factory=lambda: [1.0, 1.0])
    # Probability of the grasper (when grasper is True) and of the RCM ring for kinds not in
    # ring_kinds (0 = never).
    grasper_prob: float = 1.0
    ring_prob: float = 0.0
    # Support rods (as on bench phantoms: thin rods holding a vessel up from the table, class other):
    # probability per scene, count (inclusive range) and radius range, m (0 = never; no draw).
    support_rod_prob: float = 0.0
    support_rods: list[int] = field(default_factory=lambda: [1, 4])
    support_rod_radius: list[float] = field(default_factory=lambda: [0.001, 0.002])
    # A junction tube across the vessels' far ends (a common bile duct stand-in, class other):
    # probability per scene and radius range, m (0 = never; no draw).
    junction_prob: float = 0.0
    junction_radius: list[float] = field(default_factory=lambda: [0.003, 0.005])
