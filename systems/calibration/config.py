"""Configuration of the tool-registration stage: the instrument seen in the cloud corrects the camera pose.

``Scenario.calibration`` nests :class:`CalibrationConfig` (docs/architecture.md, "The scenario"). SI units.
"""

from dataclasses import dataclass, field


@dataclass
class CalibrationConfig:
    """The tool registration (systems/calibration/registration.py) and the two corrections it feeds."""

    # Correct the camera pose the perception uses: at each capture the shaft seen in the cloud joins the views
    # of the captures before (each with the shaft in another direction), their joint estimate corrects X_WC,
    # and the point-cloud source captures with the corrected pose. The cloud, the targets and the plans'
    # clearance then all use it.
    correct_camera: bool = True
    # Without correct_camera: correct each approved clip target by the tool seen in the capture the target
    # came from (the shaft's offset evaluated near the target), before planning.
    correct_target: bool = False
    # The last-millimetre check: the clip motion stops at the align waypoint, a capture sees the jaws'
    # shaft beside the target, and their offset measured in the one camera frame corrects the insertion.
    final_check: bool = True
    # Largest last-millimetre correction accepted, m; a larger one is refused (the plan keeps its target).
    max_final_correction_m: float = 0.003
    # Largest correction of a target before planning, m; a larger one is refused (no correction).
    max_target_correction_m: float = 0.025
    # The shaft: radius, m, and the stretch used, as distances along the shaft axis from the jaws' base
    # (frame S, S_z along the shaft, out of its end), m: [from, to] with from < to <= 0.
    shaft_radius_m: float = 0.005
    shaft_stretch_m: list[float] = field(default_factory=lambda: [-0.25, -0.004])
    # Points within this distance of the predicted shaft axis are candidates, m (covers the believed
    # transform's error at the tool: 2 mm + 0.5 deg at 1.3 m is ~13 mm).
    search_radius_m: float = 0.022
    # The stretch within this distance of the trocar point along the shaft is left out (RCM ring), m.
    trocar_gap_m: float = 0.03
    # The initial vote: centre grid step, m, and the band around the shaft surface that counts, m.
    vote_step_m: float = 0.001
    vote_band_m: float = 0.0008
    # The fit keeps points within this distance of the fitted surface, m.
    inlier_band_m: float = 0.0012
    # A fit needs at least this many inliers, spanning at least min_span_m along the axis, with an RMS
    # distance from the surface below max_rms_m.
    min_points: int = 150
    min_span_m: float = 0.04
    max_rms_m: float = 0.0006
    # Evaluating the offset at a point beyond the fitted stretch extrapolates at most this far, m.
    max_extrapolation_m: float = 0.06
    # Combining views (estimate.estimate_camera_correction): a direction counts as observed where its standard
    # deviation is below these (m for translation, rad for rotation); each line's equations carry at least
    # line_sigma_m (what the kinematics and the fit leave, m).
    observed_sigma_m: float = 0.0002
    observed_sigma_rad: float = 0.0008
    line_sigma_m: float = 0.0001
    # The prior on the camera's pose error, about the centre of the seen shaft stretches (a Gaussian of these
    # standard deviations, m and rad): it holds the directions the views do not observe at the believed pose
    # and lets the well-observed ones decide. Wider than any error the shaft search can find (search_radius_m).
    prior_sigma_m: float = 0.015
    prior_sigma_rad: float = 0.035
    # A view whose RMS distance from the joint estimate stays above this is left out (the worst first), m.
    max_view_residual_m: float = 0.0005

    def validate(self) -> None:
        """Raises ValueError naming the field that is out of range."""
        lo, hi = (list(self.shaft_stretch_m) + [0.0, 0.0])[:2]
        if len(self.shaft_stretch_m) != 2 or not lo < hi <= 0.0:
            raise ValueError("calibration.shaft_stretch_m must be [from, to] with from < to <= 0")
        for name in ("max_final_correction_m", "max_target_correction_m", "shaft_radius_m", "search_radius_m",
                     "vote_step_m", "vote_band_m", "inlier_band_m", "min_span_m", "max_rms_m",
                     "observed_sigma_m", "observed_sigma_rad", "line_sigma_m", "prior_sigma_m", "prior_sigma_rad",
                     "max_view_residual_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"calibration.{name} must be > 0")
        if self.min_points < 10:
            raise ValueError("calibration.min_points must be >= 10")
