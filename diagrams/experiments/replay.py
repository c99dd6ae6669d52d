"""`lapclip replay LOG.mcap|DIR`: re-run perception on the clouds recorded in a run's MCAP log and compare.

For every capture in the log (``/camera/points`` + ``/camera/capture``), replay segments the cloud again
(the segmenter's logged input points from ``/perception/segmentation`` where present, else the camera
cloud), localizes the result and compares it with what the run logged:

- label agreement: the fraction of points whose new label equals the logged segmentation's label (points
  matched by index when the clouds are the same, else by nearest neighbour);
- ground-truth accuracy of the new labels where the log has ground-truth labels (simulation; 3-label view);
- target shift: for each clip target found both in the log (``/perception/localization``) and now, the
  distance between the logged and the new target point p_W, in mm; a target found in only one of them
  counts as a mismatch.

It prints one table row per capture and exits 1 when any capture's disagreement exceeds
``--max-disagreement`` (percent) or a target moved more than ``--max-target-shift-mm`` or a target's
found/missing state changed; 0 otherwise; 2 for a user mistake (no such file, not an MCAP log, no clouds).
Interrupted logs (no summary) are read up to their last complete chunk.

The perception is pluggable (``replay_captures(captures, segment_fn, localize_fn)``) so it can run with a
fake segmenter in tests; the command uses ``lapclip.systems.segmenter.segmenter.Segmenter(weights=...)``
and the SplineLocalizer's logic (``localize_segmentation`` of ``lapclip.systems.localizer.system``) with
the ``localizer`` config of the scenario logged on /scenario (defaults when the log has none).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.logger.mcap_log import (
    TOPIC_CAPTURE,
    TOPIC_LOCALIZATION,
    TOPIC_POINTS,
    TOPIC_SCENARIO,
    TOPIC_SEGMENTATION,
    TOPIC_SEGMENTATION_INFO,
    LogReadResult,
    decode_point_cloud,
    iter_log,
)
from lapclip.systems.types import Segmentation, to_three_labels

log = logging.getLogger(__name__)


class ReplayError(Exception):
    """A user mistake (missing or unreadable log); the CLI prints it as one line."""


@dataclass
class Capture:
    """One capture as logged.

    Attributes:
        capture_id: the run's capture counter.
        points_C: (N, 3) float32 camera-frame cloud (/camera/points), metres.
        gt_labels: (N,) uint8 ground-truth labels, or None when unknown (logged as 255).
        X_WC: camera pose.
        seg_points_C / seg_labels: the logged segmentation's input points (M, 3) and labels (M,), or None.
        model_id: the logged segmentation's model.
        targets: the logged clip targets (dicts with vessel, index, found, p_W), or None when not localized.
    """

    capture_id: int
    points_C: np.ndarray | None = None
    gt_labels: np.ndarray | None = None
    X_WC: RigidTransform = field(default_factory=RigidTransform)
    seg_points_C: np.ndarray | None = None
    seg_labels: np.ndarray | None = None
    model_id: str = ""
    targets: list | None = None


@dataclass
class CaptureResult:
    """Replay of one capture. Fractions in [0, 1]; distances in metres (NaN when not comparable)."""

    capture_id: int
    n_points: int
    reference: str                 # "logged segmentation" | "none"
    agreement: float = math.nan    # new labels == logged labels
    gt_accuracy: float = math.nan  # new labels == ground truth (3-label view)
    target_shift_m: dict = field(default_factory=dict)   # "vessel/index" -> metres
    found_mismatch: list = field(default_factory=list)   # "vessel/index" found in only one of log / replay
    reason: str = ""               # why it could not be replayed (empty when it was)

    @property
    def max_shift_m(self) -> float:
        vals = [v for v in self.target_shift_m.values() if math.isfinite(v)]
        return max(vals) if vals else math.nan


def resolve_log_path(path: str | Path) -> Path:
    """LOG.mcap, or DIR containing log.mcap (else its only *.mcap)."""
    path = Path(path)
    if path.is_dir():
        if (path / "log.mcap").is_file():
            return path / "log.mcap"
        logs = sorted(path.glob("*.mcap"))
        if len(logs) != 1:
            raise ReplayError(f"{path}: expected log.mcap or exactly one *.mcap, found {len(logs)}")
        return logs[0]
    if not path.is_file():
        raise ReplayError(f"no such log: {path}")
    return path


def load_captures(path: str | Path) -> tuple[list[Capture], LogReadResult]:
    """Read the captures of a log (sorted by capture_id), tolerating an interrupted file.

    Raises:
        ReplayError: missing file or not an MCAP file.
    """
    path = resolve_log_path(path)
    result = LogReadResult()
    captures: dict[int, Capture] = {}

    def get(cid: int) -> Capture:
        return captures.setdefault(cid, Capture(capture_id=cid))

    topics = [TOPIC_POINTS, TOPIC_CAPTURE, TOPIC_SEGMENTATION, TOPIC_SEGMENTATION_INFO, TOPIC_LOCALIZATION]
    try:
        for m in iter_log(path, topics=topics, result=result):
            if m.topic == TOPIC_POINTS:
                pts, labels = decode_point_cloud(m.value)
                cap = get(m.sequence)
                cap.points_C = pts
                cap.gt_labels = None if np.all(labels == 255) else labels
            elif m.topic == TOPIC_CAPTURE:
                cap = get(int(m.value["capture_id"]))
                cap.X_WC = RigidTransform(np.asarray(m.value["X_WC"], dtype=float))
            elif m.topic == TOPIC_SEGMENTATION:
                cap = get(m.sequence)
                cap.seg_points_C, cap.seg_labels = decode_point_cloud(m.value)
            elif m.topic == TOPIC_SEGMENTATION_INFO:
                get(int(m.value["capture_id"])).model_id = m.value.get("model_id", "")
            elif m.topic == TOPIC_LOCALIZATION:
                get(int(m.value["capture_id"])).targets = m.value["targets"]
    except ValueError as e:
        raise ReplayError(str(e)) from None
    # Only captures whose points are known can be replayed.
    out = [c for _, c in sorted(captures.items()) if c.points_C is not None or c.seg_points_C is not None]
    return out, result


def _labels_on(reference_points: np.ndarray, points: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Labels of ``points`` carried onto ``reference_points`` (by index when identical, else nearest neighbour)."""
    if len(points) == len(reference_points) and np.array_equal(points, reference_points):
        return labels
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(reference_points)
    return labels[idx]


def _target_points(targets) -> dict:
    """'vessel/index' -> p_W (3,) or None (not found), from ClipTargets or logged target dicts."""
    out = {}
    for t in targets or []:
        if isinstance(t, dict):
            key, found, p = f"{t['vessel']}/{t['index']}", t["found"], t["p_W"]
        else:
            key, found, p = f"{t.vessel}/{t.index}", t.found, t.p_W
        p = None if p is None else np.asarray([np.nan if v is None else v for v in p], dtype=float)
        out[key] = p if found and p is not None and np.all(np.isfinite(p)) else None
    return out


def replay_capture(cap: Capture, segment_fn: Callable, localize_fn: Callable | None = None) -> CaptureResult:
    """Re-run perception on one capture and compare with the log.

    Args:
        segment_fn: points_C (N, 3) float32 -> types.Segmentation or (N,) labels.
        localize_fn: types.Segmentation -> types.Localization, or None to skip the target comparison.
    """
    points = cap.seg_points_C if cap.seg_points_C is not None else cap.points_C
    res = CaptureResult(cap.capture_id, len(points),
                        "logged segmentation" if cap.seg_labels is not None else "none")
    out = segment_fn(points)
    if isinstance(out, Segmentation):
        seg = out
        if seg.reason:
            res.reason = seg.reason
            return res
    else:
        labels = np.asarray(out).astype(np.uint8).reshape(-1)
        seg = Segmentation(points=np.asarray(points, np.float32), labels=labels,
                           scores=np.zeros((len(labels), 3), np.float32), reason="")
    seg.X_WC, seg.capture_id = cap.X_WC, cap.capture_id
    new_labels = np.asarray(seg.labels).reshape(-1)
    new_points = np.asarray(seg.points if len(seg.points) == len(new_labels) else points, np.float32)
    if cap.seg_labels is not None:
        res.agreement = float(np.mean(_labels_on(cap.seg_points_C, new_points, new_labels) == cap.seg_labels))
    if cap.gt_labels is not None and cap.points_C is not None:
        on_gt = _labels_on(cap.points_C, new_points, new_labels)
        res.gt_accuracy = float(np.mean(to_three_labels(on_gt) == to_three_labels(cap.gt_labels)))
    if localize_fn is not None and cap.targets is not None:
        loc = localize_fn(seg)
        logged, now = _target_points(cap.targets), _target_points(loc.targets)
        for key in sorted(set(logged) | set(now)):
            a, b = logged.get(key), now.get(key)
            if a is None and b is None:
                continue
            if (a is None) != (b is None):
                res.found_mismatch.append(key)
            else:
                res.target_shift_m[key] = float(np.linalg.norm(a - b))
    return res


def replay_captures(captures: list[Capture], segment_fn: Callable,
                    localize_fn: Callable | None = None) -> list[CaptureResult]:
    """``replay_capture`` for each capture, in order."""
    return [replay_capture(cap, segment_fn, localize_fn) for cap in captures]


def exceeds(result: CaptureResult, max_disagreement: float, max_shift_m: float) -> bool:
    """Whether a capture's replay disagrees with the log beyond the thresholds (disagreement as a fraction)."""
    if result.reason:
        return True
    if math.isfinite(result.agreement) and 1.0 - result.agreement > max_disagreement:
        return True
    if result.found_mismatch:
        return True
    return math.isfinite(result.max_shift_m) and result.max_shift_m > max_shift_m


def format_table(results: list[CaptureResult]) -> str:
    """The per-capture table: agreement and accuracy in %, target shift in mm."""
    def pct(v):
        return "-" if not math.isfinite(v) else f"{100 * v:.2f}"

    rows = [f"{'capture':>7} {'points':>7} {'agree %':>8} {'gt acc %':>8} {'targets':>7} {'max shift mm':>12}  note"]
    for r in results:
        shift = "-" if not math.isfinite(r.max_shift_m) else f"{1000 * r.max_shift_m:.3f}"
        note = r.reason or ("found differs: " + ", ".join(r.found_mismatch) if r.found_mismatch else "")
        rows.append(f"{r.capture_id:>7} {r.n_points:>7} {pct(r.agreement):>8} {pct(r.gt_accuracy):>8} "
                    f"{len(r.target_shift_m):>7} {shift:>12}  {note}")
    return "\n".join(rows)


# ---------------------------------------------------------------------------------------------------------
# The real perception stages (imported only when the command runs).


def default_segment_fn(weights: str | None = None) -> Callable:
    """``Segmenter(weights=...).segment`` of lapclip.systems.segmenter.segmenter."""
    from lapclip.systems.segmenter.segmenter import Segmenter

    segmenter = Segmenter(weights=weights) if weights else Segmenter()
    return segmenter.segment


def localizer_config_from_scenario(scenario_yaml: str | None):
    """The ``localizer:`` section of a logged scenario YAML as a LocalizerConfig (defaults where absent or
    unreadable), and a note saying which was used."""
    from pydrake.common.yaml import yaml_load_typed

    from lapclip.systems.localizer.config import LocalizerConfig

    if not scenario_yaml:
        return LocalizerConfig(), "default localizer config (no scenario in the log)"
    try:
        config = yaml_load_typed(schema=LocalizerConfig, data=scenario_yaml, child_name="localizer",
                                 defaults=LocalizerConfig(), allow_schema_with_no_yaml=True)
        return config, "the logged scenario's localizer config"
    except Exception as e:  # an older/other scenario layout: fall back, and say so
        return LocalizerConfig(), f"default localizer config (logged scenario unreadable: {str(e).splitlines()[0]})"


def default_localize_fn(config=None) -> Callable:
    """``localize_segmentation(seg, config)`` of lapclip.systems.localizer.system (the SplineLocalizer's
    pure logic), with a LocalizerConfig (default config when None)."""
    from lapclip.systems.localizer.config import LocalizerConfig
    from lapclip.systems.localizer.system import localize_segmentation

    config = config or LocalizerConfig()
    return lambda seg: localize_segmentation(seg, config)[0]


def read_scenario_yaml(path: str | Path) -> str | None:
    """The resolved scenario YAML logged on /scenario, or None."""
    for m in iter_log(resolve_log_path(path), topics=[TOPIC_SCENARIO]):
        return m.value.message
    return None
