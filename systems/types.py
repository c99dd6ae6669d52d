"""Value types that travel on the diagram's abstract ports.

Every stage of lapclip passes one of these dataclasses to the next. They are plain data (numpy arrays,
Drake math types) so each stage can be unit-tested by building a value by hand, fixing it on an input
port, and reading the output.

Conventions (docs/architecture.md): SI units (metres, radians, seconds); monogram frame names (``X_WC`` is
the pose of the camera frame C in the world W). Shapes stay fixed when something is missing: arrays
are NaN-filled and a ``reason`` string says why.

Values on ports are immutable by convention: a stage makes a new value instead of changing one it
received. Drake copies abstract state and port values (deepcopy for Python objects) on every update;
the value classes below therefore share themselves on deepcopy (``_Immutable``), which keeps a 1 kHz
loop from copying plans and clouds thousands of times a second.

The way forward carries perception and plans (``Cloud``, ``Segmentation``, ``Localization``, ``Plan``); the
way back carries what the controller, the gate and the simulation report (``ControllerStatus``,
``GateEvent``, ``PlacedClip``, ``ClipRecord``), frozen dataclasses read by attribute, each with a
``to_dict`` or ``dataclasses.asdict`` view where a log writes it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform

# Class ids (docs/architecture.md "Classes").
BACKGROUND = 0
TARGET_DUCT = 1
TARGET_ARTERY = 2
GALLBLADDER = 3
FAT = 4
DUCT_OTHER = 5
ARTERY_OTHER = 6
NUM_CLASSES = 7
CLASS_NAMES = ("background", "target_duct", "target_artery", "gallbladder", "fat", "duct_other",
               "artery_other")

# The two vessels, in the order their targets appear everywhere (duct first, as label 1).
VESSELS = ("cystic_duct", "cystic_artery")
VESSEL_TARGET_LABEL = {"cystic_duct": TARGET_DUCT, "cystic_artery": TARGET_ARTERY}
TARGETS_PER_VESSEL = 3


class _Immutable:
    """Mixin: deepcopy returns the object itself (values on ports are never mutated in place)."""

    def __deepcopy__(self, memo):
        return self


def to_three_labels(labels: np.ndarray) -> np.ndarray:
    """Map 7-class labels onto the 3-label view of phantom/real data (0 background, 1 duct, 2 artery)."""
    labels = np.asarray(labels)
    out = np.zeros_like(labels)
    out[labels == TARGET_DUCT] = TARGET_DUCT
    out[labels == TARGET_ARTERY] = TARGET_ARTERY
    return out


@dataclass
class Cloud(_Immutable):
    """A (usually preprocessed) point cloud in the camera frame C.

    Attributes:
        points: (N, 3) float32, metres, frame C.
        X_WC: camera pose in the world.
        time: capture time, seconds (simulation or wall clock).
        labels: (N,) uint8 ground-truth labels where known (simulation), else None.
        capture_id: counts captures from 0; -1 when nothing was captured yet.
        reason: empty when the cloud is usable, else why not (e.g. "camera returned no points").
    """

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    X_WC: RigidTransform = field(default_factory=RigidTransform)
    time: float = 0.0
    labels: np.ndarray | None = None
    capture_id: int = -1
    reason: str = "no capture yet"

    @property
    def ok(self) -> bool:
        return not self.reason and len(self.points) > 0


@dataclass
class Segmentation(_Immutable):
    """Per-point result of the segmenter, in the camera frame C.

    Attributes:
        points: (N, 3) float32, metres, frame C (the segmenter's input cloud).
        labels: (N,) uint8 in {0, 1, 2} (background, target duct, target artery); with the segmenter's
            region decoding (SegmenterConfig.decode) one contiguous region per vessel, so not always
            the argmax of ``scores``.
        scores: (N, 3) float32 per-class probabilities of the merged 3-way scores.
        X_WC: camera pose the cloud was captured from.
        model_id: which network/weights produced it.
        elapsed_s: inference wall time.
        capture_id: the Cloud it came from.
        reason: empty when segmented, else why not ("not segmented: ...").
    """

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    labels: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.uint8))
    scores: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    X_WC: RigidTransform = field(default_factory=RigidTransform)
    model_id: str = ""
    elapsed_s: float = 0.0
    capture_id: int = -1
    reason: str = "not segmented yet"

    @property
    def ok(self) -> bool:
        return not self.reason


@dataclass
class ClipTarget(_Immutable):
    """One clip target on a vessel, with the full clip pose.

    Attributes:
        vessel: "cystic_duct" or "cystic_artery".
        index: 0, 1, 2 along the vessel from the gallbladder neck.
        fraction: arc-length fraction of the spline (0.35, 0.5, 0.65 by default).
        p_W: (3,) target point on the vessel centreline, world frame (NaN when not found).
        tangent_W: (3,) unit vessel tangent at the target, pointing from the gallbladder neck onwards.
        X_WT: desired pose of the clip applier tip frame T (docs/architecture.md) at the target.
        found: False when there is no spline for the vessel.
        flags: human-readable warnings (e.g. "shaft within 25 deg of the vessel").
    """

    vessel: str
    index: int
    fraction: float
    p_W: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    tangent_W: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    X_WT: RigidTransform = field(default_factory=RigidTransform)
    found: bool = False
    flags: tuple[str, ...] = ()

    def replace(self, **changes) -> ClipTarget:
        return dataclasses.replace(self, **changes)


@dataclass
class VesselStatus(_Immutable):
    """What the localizer found for one vessel."""

    vessel: str
    found: bool = False
    n_points: int = 0
    residual_m: float = float("nan")
    reason: str = "not localized yet"


@dataclass
class Localization(_Immutable):
    """Output of the spline localizer for one capture.

    Attributes:
        splines_W / splines_C: vessel name -> fitted spline object (lapclip.systems.localizer.spline.
            VesselSpline) in the world / camera frame, or None when not found.
        targets: the 6 clip targets (3 per vessel, duct first), NaN-filled when not found.
        status: vessel name -> VesselStatus.
        capture_id: the capture it came from.
    """

    splines_W: dict = field(default_factory=dict)
    splines_C: dict = field(default_factory=dict)
    targets: list[ClipTarget] = field(default_factory=list)
    status: dict = field(default_factory=dict)
    capture_id: int = -1


# Render labels: SceneGraph perception label of a geometry of class c is CLASS_RENDER_LABEL_OFFSET + c.
# Any other label (robot bodies, which MultibodyPlant labels with their body index; kEmpty; ...) is
# background. The offset keeps class ids clear of MultibodyPlant's automatic body-index labels.
CLASS_RENDER_LABEL_OFFSET = 1000


def render_labels_to_classes(label_image: np.ndarray) -> np.ndarray:
    """Map a label image (int) to class ids (uint8): offset labels become classes, the rest background."""
    lab = np.asarray(label_image).astype(np.int64) - CLASS_RENDER_LABEL_OFFSET
    out = np.where((lab >= 0) & (lab < NUM_CLASSES), lab, BACKGROUND)
    return out.astype(np.uint8)


@dataclass
class Plan(_Immutable):
    """A planned, verified clip motion, as the operator reviews it and the controller executes it.

    Attributes:
        plan_id: unique id; the operator approves exactly this id, and any change makes a new id.
        vessel, index: which clip target it serves.
        X_WT_target: the clip pose it reaches.
        t_s: (K,) sample times from 0, seconds.
        q: (K, 7) joint positions at t_s (rad); the controller interpolates between samples.
        p_WT: (K, 3) tip positions at t_s (world), for display and tracking.
        R_WT: (K, 3, 3) tip orientations at t_s.
        phase: (K,) str phase names at t_s ("approach", "align", "insert", "retract").
        t_insert_end_s: time at which the tip reaches the target (clip may be closed there).
        duration_s: total duration (approach + insertion; retraction is a separate plan).
        ok: passed verification.
        reason: why it failed verification (empty when ok).
        verification: figures: max joint-limit margin, max |qdot|/limit, max |qddot|/limit, max RCM error (m),
            min clearance (m), ...
    """

    plan_id: str
    vessel: str
    index: int
    X_WT_target: RigidTransform
    t_s: np.ndarray
    q: np.ndarray
    p_WT: np.ndarray
    R_WT: np.ndarray
    phase: np.ndarray
    t_insert_end_s: float
    duration_s: float
    ok: bool = False
    reason: str = "not verified"
    verification: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------------
# The way back: what the controller, the gate and the clip evaluator report (frozen: made new, never edited).

_NAN = float("nan")


@dataclass(frozen=True)
class ControllerStatus(_Immutable):
    """The RcmController's ``status`` output: what it executes and why it holds.

    Attributes:
        mode: "idle", "executing", "done", "hold", "fault" or "stopped" (its ``hold`` input: STOP pressed).
        phase: the phase of the plan being executed ("approach", "align", "insert", "retract"), else the mode.
        plan_id: the plan being (or last) executed or refused; "" when none.
        progress: fraction of the plan's duration elapsed, 0..1.
        done: mode is "done" (the plan ``done_plan_id`` finished).
        done_plan_id: id of the last plan that finished; "" when none.
        holding: mode is "hold", "fault" or "stopped": the arm holds its last command (stopped: the
            measured position latched at the press).
        refused_plan_id: id of the last plan refused (not verified, wrong start, ...); "" when none.
        rcm_error_m: distance of the trocar point from the shaft axis in the commanded configuration at the
            last step, m (NaN before the first tracking step).
        rcm_error_measured_m: the same for the measured configuration, m.
        max_rcm_error_m: largest measured RCM error since the current plan started, m.
        tracking_error_m: tip position error (reference minus commanded) at the last step, m.
        tracking_error_rad: tip orientation error at the last step, rad.
        solver: the last QP status ("not run" before the first).
        reason: why the controller holds or refused; "" when all is well.
    """

    mode: str = "idle"
    phase: str = "idle"
    plan_id: str = ""
    progress: float = 0.0
    done: bool = False
    done_plan_id: str = ""
    holding: bool = False
    refused_plan_id: str = ""
    rcm_error_m: float = _NAN
    rcm_error_measured_m: float = _NAN
    max_rcm_error_m: float = _NAN
    tracking_error_m: float = _NAN
    tracking_error_rad: float = _NAN
    solver: str = "not run"
    reason: str = ""

    def to_dict(self) -> dict:
        """The fields as a dict, in declaration order (the /status/rcm_controller log message)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class GateEvent(_Immutable):
    """One decision or happening at the operator gate (its append-only ``events`` output, /operator/events).

    Fields that do not belong to an event's type are None; ``to_dict`` leaves them out.

    Attributes:
        t: simulation time of the event, s.
        type: what happened: "next_clip", "capture", "review_target", "swap_identity", "plan", "review_plan",
            "approve", "approval_mismatch", "executed", "close", "close_declined", "plan_retract",
            "review_retract", "clip_failed", "stopped" (STOP pressed: the arm holds), "after_stop" (the
            operator's answer: retract or end), "fault", "done".
        vessel, index: the clip being worked on (None before the first clip).
        action: the operator's answer (an operators.Decision action: "approve", "adjust", ...).
        plan_id: the plan the event is about.
        approved_id: the plan id the operator's approval named (review events).
        shift_m: the operator's move of the target along its spline, m (target reviews).
        note: the operator's free text.
        found: the reviewed target had a spline.
        plan_ok: the reviewed plan passed verification.
        ok: a new plan passed verification ("plan", "plan_retract").
        reason: why (a refusal, a failure, the end of the procedure).
        duration_s: a new plan's duration, s.
        outcome: how the procedure ended ("completed", "aborted", "fault"; "done" events).
        capture_request: the capture counter requested ("capture" events).
        swapped: the duct/artery identity is now swapped ("swap_identity" events).
        clearance_m: the smallest shaft clearance the new plan was verified with, m ("plan", "plan_retract").
        check_clearance_m: the simulator's phantom-mesh clearance at the same samples, m (a check, never deciding).
        correction_mm: (3,) the tool registration's correction of the target in W, mm; change_mm: how far it
            moves the pose planned before, mm ("tool_correction", "final_check"; ``ok``: applied).
        by: who made the decision or pressed STOP ("scripted", "terminal", "meshcat", "page:<n>@<address>").
    """

    t: float
    type: str
    vessel: str | None = None
    index: int | None = None
    action: str | None = None
    plan_id: str | None = None
    approved_id: str | None = None
    shift_m: float | None = None
    note: str | None = None
    found: bool | None = None
    plan_ok: bool | None = None
    ok: bool | None = None
    reason: str | None = None
    duration_s: float | None = None
    outcome: str | None = None
    capture_request: int | None = None
    swapped: bool | None = None
    clearance_m: float | None = None
    check_clearance_m: float | None = None
    correction_mm: tuple | None = None
    change_mm: float | None = None
    by: str | None = None

    def to_dict(self) -> dict:
        """The fields that belong to this event (not None), in declaration order (the logged message)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}


@dataclass(frozen=True)
class PlacedClip(_Immutable):
    """A closed clip as simulation scores it against the true centreline (docs/architecture.md, "Metrics").

    Attributes:
        vessel, index: which clip.
        t_s: simulation time of the closing, s.
        X_WT: the measured tip pose at closing (where the clip body is placed).
        plan_id: the executed plan that brought the jaws there.
        success: lateral error < 0.75 mm, angle < 20 deg and the vessel within the jaws.
        lateral_error_m: distance along T's x axis from the jaw centre to the vessel's crossing of the jaw
            plane, m.
        angle_error_rad: angle between the vessel's tangent there and T's y axis, rad (NaN: no crossing).
        along_shaft_m: the crossing's offset along T's z axis, m (NaN: no crossing).
        reason: why it failed ("" on success).
        target_error_m: distance of the localized target from the true centreline, m (NaN: unknown).
        tip_error_m: distance of the tip from the localized target, m (NaN: unknown).
        tracking_error_m: distance of the tip from the pose the executed plan reached, m (NaN: unknown).
    """

    vessel: str
    index: int
    t_s: float
    X_WT: RigidTransform
    plan_id: str = ""
    success: bool = False
    lateral_error_m: float = _NAN
    angle_error_rad: float = _NAN
    along_shaft_m: float = _NAN
    reason: str = ""
    target_error_m: float = _NAN
    tip_error_m: float = _NAN
    tracking_error_m: float = _NAN


@dataclass(frozen=True)
class ClipRecord(_Immutable):
    """What happened to one clip at the gate (the report's row before ground-truth scoring).

    Attributes:
        vessel, index: which clip.
        status: "pending", "closed", "skipped", "failed", "aborted" or "stopped" (STOP, then retracted
            without closing).
        reacquisitions: captures requested again for this clip.
        target: the clip target it was closed at (None until closed).
        plan_id: the executed clip plan (approach, align, insert) at closing; "" until closed.
        plan_ids: every plan approved for this clip, in order (clip plans and retractions); the controller's
            figures (RCM error) are matched to the clip by these ids.
        t_close_s: simulation time of the closing, s (NaN until closed).
        q_close: (7,) measured joint positions at closing, rad (None until closed).
        X_WT_planned: the clip pose the executed plan reached (the planner's X_WT_target); None until closed.
        reason: why it was skipped, failed or aborted ("" otherwise).
    """

    vessel: str
    index: int
    status: str = "pending"
    reacquisitions: int = 0
    target: ClipTarget | None = None
    plan_id: str = ""
    plan_ids: tuple[str, ...] = ()
    t_close_s: float = _NAN
    q_close: np.ndarray | None = None
    X_WT_planned: RigidTransform | None = None
    reason: str = ""

    def replace(self, **changes) -> ClipRecord:
        return dataclasses.replace(self, **changes)


def swap_localization(loc: Localization) -> Localization:
    """The localization with the duct and artery identities exchanged (splines, targets, status).

    On identical tubes the identity is the phantom's convention; the operator, who has positively
    identified the structures, may swap what perception called duct and artery (the gate's "swap").
    """
    other = {VESSELS[0]: VESSELS[1], VESSELS[1]: VESSELS[0]}

    def rekey(d: dict) -> dict:
        return {other.get(k, k): v for k, v in d.items()}

    status = {other.get(k, k): (dataclasses.replace(v, vessel=other.get(k, k)) if isinstance(v, VesselStatus) else v)
              for k, v in loc.status.items()}
    targets = [t.replace(vessel=other.get(t.vessel, t.vessel)) for t in loc.targets]
    targets.sort(key=lambda t: (VESSELS.index(t.vessel) if t.vessel in VESSELS else 99, t.index))
    return Localization(splines_W=rekey(loc.splines_W), splines_C=rekey(loc.splines_C), targets=targets,
                        status=status, capture_id=loc.capture_id)
