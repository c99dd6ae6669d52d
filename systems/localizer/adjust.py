"""Operator adjustments of clip targets, as pure functions returning new targets with new poses.

All take the vessel's spline in W (the one the targets were made on) and the trocar point, so the
new pose follows the same rules as the originals (:mod:`targets`). Arc lengths in metres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lapclip.systems.localizer.targets import target_at
from lapclip.systems.types import ClipTarget


def target_arc_length(target: ClipTarget, spline_W) -> float:
    """Arc length of a target on its spline (from its fraction), metres."""
    return float(target.fraction) * spline_W.length


def _keep_flags(target: ClipTarget) -> tuple[str, ...]:
    """The flags that describe the spline (not the pose): carried over to a moved target."""
    return tuple(f for f in target.flags if f.startswith(("corrected", "surface")))


def move_target(target: ClipTarget, spline_W, delta_s_m: float, p_WR, min_clip_angle_rad: float) -> ClipTarget:
    """Move a target along its spline by a signed arc length (clamped to the spline; flagged if so).

    Args:
        target: a found target made on ``spline_W``.
        spline_W: VesselSpline in W.
        delta_s_m: signed arc length, metres (positive: towards the common bile duct).
        p_WR: (3,) trocar point in W.
        min_clip_angle_rad: flag threshold of the shaft-to-vessel angle.
    Returns:
        A new ClipTarget (new point, tangent, pose, fraction).
    Raises:
        ValueError when the target was not found or delta_s_m is not finite.
    """
    if not target.found or spline_W is None:
        raise ValueError(f"cannot move {target.vessel} target {target.index}: no spline")
    if not np.isfinite(delta_s_m):
        raise ValueError(f"move distance must be finite, got {delta_s_m}")
    s = target_arc_length(target, spline_W) + float(delta_s_m)
    return target_at(spline_W, target.vessel, target.index, s, np.asarray(p_WR, float), min_clip_angle_rad,
                     _keep_flags(target))


def set_spacing(targets: Sequence[ClipTarget], spline_W, spacing_m: float, p_WR,
                min_clip_angle_rad: float) -> list[ClipTarget]:
    """Re-space one vessel's targets evenly by ``spacing_m`` of arc length around their middle one.

    The middle target (by arc length) stays; the others go to s_mid + (i - mid) * spacing (clamped to the
    spline). Indices are kept in order along the vessel.
    Raises:
        ValueError for a non-positive spacing, mixed vessels or targets without a spline.
    """
    targets = list(targets)
    if not targets:
        return []
    if not spacing_m > 0:
        raise ValueError(f"spacing must be > 0, got {spacing_m}")
    if len({t.vessel for t in targets}) != 1:
        raise ValueError("set_spacing takes the targets of one vessel")
    if not all(t.found for t in targets) or spline_W is None:
        raise ValueError(f"cannot re-space {targets[0].vessel} targets: no spline")
    order = sorted(range(len(targets)), key=lambda i: targets[i].fraction)
    mid = (len(targets) - 1) / 2.0
    s_mid = float(np.mean([target_arc_length(targets[order[int(np.floor(mid))]], spline_W),
                           target_arc_length(targets[order[int(np.ceil(mid))]], spline_W)]))
    out = []
    for rank, i in enumerate(order):
        t = targets[i]
        out.append(target_at(spline_W, t.vessel, rank, s_mid + (rank - mid) * spacing_m,
                             np.asarray(p_WR, float), min_clip_angle_rad, _keep_flags(t)))
    return out


def reorder_targets(targets: Sequence[ClipTarget], order: Sequence[int]) -> list[ClipTarget]:
    """The targets in a new (execution) order: ``order`` is a permutation of range(len(targets)).

    The targets keep their ``index`` (their place along the vessel); only the list order changes.
    Raises:
        ValueError when ``order`` is not a permutation.
    """
    targets = list(targets)
    if sorted(order) != list(range(len(targets))):
        raise ValueError(f"order must be a permutation of 0..{len(targets) - 1}, got {list(order)}")
    return [targets[i].replace() for i in order]


def sort_along_vessel(targets: Sequence[ClipTarget]) -> list[ClipTarget]:
    """One vessel's targets sorted by arc-length fraction, with indices renumbered 0, 1, ... ."""
    ordered = sorted(targets, key=lambda t: t.fraction)
    return [t.replace(index=i) for i, t in enumerate(ordered)]
