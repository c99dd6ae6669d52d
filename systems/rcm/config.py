"""Configs of the RCM stage (nested in the Scenario as Scenario.planner and Scenario.controller).

Plain dataclasses loadable by ``pydrake.common.yaml.yaml_load_typed``. SI units: m, rad, s.
"""


from dataclasses import dataclass, field


@dataclass
class QpConfig:
    """Weights and settings of the RCM diff-IK QP (systems/rcm/qp.py)."""

    # Diagonal weight of the tip twist rows [wx, wy, wz, vx, vy, vz]; rotation rows in (rad/s)^-2,
    # translation rows in (m/s)^-2 scaled so 1 mm/s counts like ~0.1 rad/s.
    task_weight: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0, 100.0, 100.0, 100.0])
    # Damping on |v|^2 (keeps the problem strictly convex near singularities).
    eps: float = 1e-6
    # Weight of the joint-centring (null-space) term, relative to the task.
    centring_weight: float = 1e-3
    # Gain (1/s) of the centring velocity k_c (q_nominal - q).
    centring_gain: float = 2.0
    # Fraction of the lateral RCM error removed per control step (0..1].
    rcm_gain: float = 0.2
    # OSQP absolute / relative tolerances and iteration cap.
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    max_iter: int = 1000


@dataclass
class PtsdLimitsConfig:
    """Limits on the ptsd task space about the trocar (rad, m)."""

    # Largest |pan| and |tilt| (rad): the shaft's cone about the trocar axis R_z.
    pan_max: float = 1.0
    tilt_max: float = 1.0
    # Tip depth range beyond the trocar point (m).
    depth_min: float = 0.0
    depth_max: float = 0.30


@dataclass
class CloudClearanceConfig:
    """Shaft clearance from the capture a plan was made from (systems/rcm/occupancy.py), m.

    The occupancy is every preprocessed point of the capture except the tool's own (at the capture's
    joint positions), the trocar's surroundings and the target vessel inside the open jaws, plus the
    space behind each seen point along its camera ray (the camera sees only the front of the tissue).
    """

    # Depth behind each seen surface, along the camera ray, treated as occupied, and its sampling step.
    behind_m: float = 0.01
    behind_step_m: float = 0.002
    # Subtracted from every distance: the camera's noise and the 3 mm voxel grid's spacing.
    noise_margin_m: float = 0.0015
    # Spacing of the query samples along the shaft axis.
    sample_spacing_m: float = 0.002
    # The target vessel's points inside the open jaws, dropped: within this distance of the line
    # through T along T's y axis (the vessel's course) and within jaw_reach_m of T along it.
    vessel_radius_m: float = 0.005
    jaw_reach_m: float = 0.004
    # The tool's own points, dropped: within this distance of its axis at the capture's pose.
    tool_radius_m: float = 0.01
    # Shaft samples closer than this to the trocar point (the shaft's pivot, in the body wall) are not
    # checked.
    trocar_clear_m: float = 0.02
    # Distances beyond this are reported as this (the query stops searching there).
    max_distance_m: float = 0.05

    def validate(self) -> None:
        for name in ("behind_step_m", "sample_spacing_m", "max_distance_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"cloud.{name} must be > 0 (got {getattr(self, name)})")
        for name in ("behind_m", "noise_margin_m", "vessel_radius_m", "jaw_reach_m", "tool_radius_m",
                     "trocar_clear_m"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"cloud.{name} must be >= 0 (got {getattr(self, name)})")


# Which scene the planner verifies clearance against (PlannerConfig.clearance).
CLEARANCE_SOURCES = ("cloud", "truth", "none")


@dataclass
class PlannerConfig:
    """Clip motion planning: phases, interpolation, time scaling and verification."""

    # Depth offset of the waypoint before insertion (m): the paper's 2.3 cm (the jaw length); the
    # approach ends here, the spin alignment happens here, insertion starts from here.
    standoff_m: float = 0.023
    # Path sampling: at most this tip travel (m) and this rotation (rad) between joint waypoints.
    path_step_m: float = 0.01
    path_step_rad: float = 0.1
    # ... and (the search's paths) at most this change of any joint (rad), more samples where needed.
    path_step_joint_rad: float = 0.1
    # Iterations of diff-IK per path sample, and the convergence tolerances (m, rad).
    ik_iterations: int = 30
    ik_tol_m: float = 2e-5
    ik_tol_rad: float = 2e-4
    # Joint centring in the planning IK (first two iterations of each sample): weight and gain (per
    # iteration) towards the middle of the joint range; resolves the redundant DoF away from limits.
    ik_centring_weight: float = 1e-3
    ik_centring_gain: float = 0.05
    # Largest joint change (rad) between consecutive path samples; more means a configuration flip.
    max_joint_step_rad: float = 0.3
    # Fraction of the Panda's joint velocity / acceleration limits given to toppra.
    velocity_margin: float = 0.8
    acceleration_margin: float = 0.8
    # Tip speed limit (m/s) anywhere, and near tissue (within near_tissue_m of the target).
    tip_speed_max: float = 0.05
    tip_speed_near_tissue: float = 0.01
    near_tissue_m: float = 0.03
    # Angular speed limit (rad/s) of the ptsd rotations (pan, tilt, spin), largest of the three.
    tip_angular_speed_max: float = 0.25
    # Time scaling of each phase: "topp" (the planner's own, systems/rcm/paths.py) or "toppra" (the
    # toppra package, slower), on this many grid points per phase.
    time_scaling: str = "topp"
    toppra_gridpoints: int = 40
    # Sample period (s) of the stored plan (the controller interpolates between samples).
    sample_dt: float = 0.02
    # Verification: max RCM error (m), min shaft clearance from the scene (m), limit on the tip error
    # of the joint path against the ptsd path (m), a margin kept from the joint limits (rad).
    max_rcm_error_m: float = 0.5e-3
    min_clearance_m: float = 0.0
    max_path_error_m: float = 0.3e-3
    joint_limit_margin_rad: float = 0.01
    # Every n-th plan sample is checked with the (possibly slow) scene_query callback.
    clearance_every: int = 5
    # What decides the clearance: "cloud" (the capture the plan was made from, the same on the bench
    # and the arm; simulation records the phantom-mesh figure beside it), "truth" (the phantom's meshes,
    # simulation only) or "none".
    clearance: str = "cloud"
    cloud: CloudClearanceConfig = field(default_factory=CloudClearanceConfig)
    # Retraction: depth (m) of the tip beyond the trocar at the end of a retraction. 12 cm (6-8 cm back
    # from the targets): clear of the tissue, and a path the wrist can follow without leaving its
    # configuration branch; at 5 cm the retraction of most bench clips jumps by 80+ deg in joint space,
    # and the planner (which checks the retraction of every clip plan) then refuses the clip.
    retract_depth_m: float = 0.12
    # Rejection: the start pose must already pass the shaft through the trocar within this (m).
    max_start_rcm_error_m: float = 1e-3
    # Largest misalignment (rad) between the target's z axis and the shaft through the trocar.
    max_target_misalignment_rad: float = 0.05
    # The jaw may close up to this far (rad) from the exact spin when the exact one has no continuous
    # joint path: the clip still succeeds within 20 deg of the vessel, and the independent IK of the
    # reachability sweep allows 10 deg. Tried after every exact candidate failed, smallest first.
    spin_tolerance_rad: float = 0.1745
    # The joint-path search (systems/rcm/search.py): coarse layers at most this tip travel (m) and
    # rotation (rad) apart; the joint that parameterizes the redundancy (0-based) and its lane spacing
    # (rad); the largest joint change between layers (rad).
    search_step_m: float = 0.08
    search_step_rad: float = 0.5
    search_lane_joint: int = 2
    search_lane_step_rad: float = 0.1
    search_max_step_rad: float = 0.6
    # Lanes a chain may move between consecutive layers (and by which new lanes open from live ones).
    search_lane_spread: int = 3
    # Try q0's own lane alone first (no lane changes; cheaper), then the whole search.
    search_single_lane_first: bool = False
    # After the search (and only for a target the certificate finds reachable): the diff-IK tracking
    # of the same candidates (slower, local).
    diff_ik_fallback: bool = True
    # ptsd limits.
    limits: PtsdLimitsConfig = field(default_factory=PtsdLimitsConfig)
    qp: QpConfig = field(default_factory=QpConfig)

    def validate(self) -> None:
        if self.time_scaling not in ("topp", "toppra"):
            raise ValueError(f"time_scaling must be topp or toppra (got '{self.time_scaling}')")
        if self.search_lane_joint not in range(7):
            raise ValueError(f"search_lane_joint must be a joint index 0-6 (got {self.search_lane_joint})")
        for name in ("search_step_m", "search_step_rad", "search_lane_step_rad", "search_max_step_rad"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0 (got {getattr(self, name)})")
        if self.clearance not in CLEARANCE_SOURCES:
            raise ValueError(f"clearance must be one of {', '.join(CLEARANCE_SOURCES)} "
                             f"(got '{self.clearance}')")
        self.cloud.validate()


@dataclass
class ControllerConfig:
    """RcmController (1 kHz tracking of a plan's tip trajectory with the RCM QP)."""

    # Control period (s).
    period_s: float = 1e-3
    # Proportional gains (1/s) on the tip position and rotation error.
    kp_position: float = 20.0
    kp_rotation: float = 20.0
    # Hold (fault) when the RCM error of the commanded configuration exceeds this (m).
    max_rcm_error_m: float = 1e-3
    # Hold when |q_measured - q_commanded| exceeds this on any joint (rad): a jumping state.
    max_tracking_deviation_rad: float = 0.05
    # Hold when the measured state has not changed for this many steps while commanding motion.
    stale_steps: int = 200
    # A plan is executed only if its first sample is within this of the measured q (rad).
    max_plan_start_deviation_rad: float = 0.02
    # The motion counts as done when the plan has ended and the tip is within these (m, rad).
    done_tol_m: float = 0.2e-3
    done_tol_rad: float = 5e-3
    # After the plan's end time, keep converging for at most this long (s) before reporting done.
    settle_time_s: float = 0.5
    qp: QpConfig = field(default_factory=QpConfig)
