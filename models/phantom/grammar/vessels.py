"""Vessel trees of the phantom grammar: two cystic tubes and what they join, in frame P (m).

Two tubes leave the gallbladder: the *apex* tube from the neck's tip and the *body* tube from higher up
the body. Their trees are drawn independently:

- apex tree: ``junction`` (its far end enters a common-bile-duct-like tube, class 0, crossing the course),
  ``junction_branch`` (the same with a second duct joining that tube from behind, a hepatic duct), or
  ``free`` (a capped end);
- body tree: ``parent`` (its far end joins a parent vessel, class 0), ``branched`` (a side branch leaves it
  beyond its target region, class 0), or ``free``.

Which tube is the cystic duct is the draw's *identity convention*: ``anatomical`` (the apex tube is the
duct, as in most anatomy and phantoms) or ``swapped``; the duct's far end goes to +y or -y of P by a coin,
and the two diameters are drawn independently, so neither the side nor the calibre names a vessel.
Centrelines are clamped cubic B-splines through a random number of control points with a random wiggle,
resampled every 2 mm; every draw in a fixed order from the generator passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import BSpline

from lapclip.systems.geometry import arc_lengths, min_curvature_radius, point_at_arc_length, resample_polyline

SPACING = 0.002
APEX_TREES = ("junction", "junction_branch", "free")
BODY_TREES = ("parent", "branched", "free")
LENGTH_LIMITS = (0.075, 0.140)


class Reject(Exception):
    """One draw's geometry failed a check (the message says which); the builder redraws."""


def bspline(ctrl: np.ndarray) -> np.ndarray:
    """Clamped uniform cubic B-spline through the control points (K >= 4, 3), every SPACING."""
    ctrl = np.asarray(ctrl, float)
    k = len(ctrl)
    knots = np.concatenate([np.zeros(3), np.linspace(0.0, 1.0, k - 2), np.ones(3)])
    curve = BSpline(knots, ctrl, 3)(np.linspace(0.0, 1.0, 60 * k))
    return resample_polyline(curve, spacing=SPACING, min_points=20)


def course(rng, start: np.ndarray, lead: np.ndarray, end: np.ndarray, wiggle: float) -> np.ndarray:
    """A centreline from ``start`` (leaving along ``lead``) to ``end``: 2-4 interior control points on the
    chord, displaced by N(0, wiggle) across it."""
    n_inner = int(rng.integers(1, 4))
    chord = end - start
    f = (np.arange(n_inner) + rng.uniform(0.25, 0.75, n_inner)) / n_inner * 0.65 + 0.2
    inner = start[None] + f[:, None] * chord[None] + rng.normal(0.0, wiggle, (n_inner, 3)) * [0.6, 1.0, 0.7]
    lead = lead / np.linalg.norm(lead)
    first = start + min(0.25 * np.linalg.norm(chord), 0.02) * lead
    return bspline(np.vstack([start, first, inner, end]))


def check_tube(name: str, line: np.ndarray, radius: float) -> None:
    length = arc_lengths(line)[-1]
    if not LENGTH_LIMITS[0] <= length <= LENGTH_LIMITS[1]:
        raise Reject(f"{name} length {length * 1e3:.0f} mm")
    rc = min_curvature_radius(line)
    if rc < max(3.0 * radius, 0.006):
        raise Reject(f"{name} kinks (curvature radius {rc * 1e3:.1f} mm)")
    if np.min(line[:, 2]) - radius < 0.003:
        raise Reject(f"{name} touches the table")


def segment_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between the vertices of two densely sampled polylines (M, 3), (K, 3), m."""
    return float(np.min(np.linalg.norm(a[:, None] - b[None], axis=-1)))


@dataclass
class Tree:
    """The drawn vessel tree: the two cystic centrelines and radii by name, the extra tubes (class 0)."""

    centrelines: dict[str, np.ndarray]
    radii: dict[str, float]
    extras: list[tuple[str, np.ndarray, float]] = field(default_factory=list)  # (name, centreline, radius)
    structure: dict = field(default_factory=dict)


def _dense(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    return resample_polyline(np.stack([p0, p1]), spacing=SPACING, min_points=4)


def _cross_tube(rng, through: np.ndarray, course_dir: np.ndarray, avoid: list[tuple[np.ndarray, float]],
                radius: float, name: str) -> np.ndarray:
    """A straight tube through ``through`` roughly across ``course_dir`` (yawed +-35 deg, pitched +-15
    deg), 15-50 mm to either side, each side shortened until it clears the ``avoid`` tubes by 1.5 mm."""
    yaw = np.radians(rng.uniform(-35.0, 35.0))
    pitch = np.radians(rng.uniform(-15.0, 15.0))
    across = np.cross([0.0, 0.0, 1.0], course_dir)
    across /= np.linalg.norm(across)
    c, s = np.cos(yaw), np.sin(yaw)
    d = c * across + s * course_dir / np.linalg.norm(course_dir)
    d = np.cos(pitch) * d + np.sin(pitch) * np.array([0.0, 0.0, 1.0])
    ends = []
    for sign in (1.0, -1.0):
        length = rng.uniform(0.015, 0.050)
        while True:
            seg = _dense(through, through + sign * length * d)
            if all(segment_distance(seg, line) > r + radius + 0.0015 for line, r in avoid):
                break
            length -= 0.004
            if length < 0.006:
                raise Reject(f"{name} cannot clear the other vessel")
        ends.append(through + sign * length * d)
    line = _dense(ends[1], ends[0])
    if np.min(line[:, 2]) - radius < 0.002:
        raise Reject(f"{name} touches the table")
    return line


def draw_tree(rng, neck: np.ndarray, body_start: np.ndarray, lead: np.ndarray, course_dir: np.ndarray,
              swap_prob: float = 0.25) -> Tree:
    """Draw both tubes and their trees (module docstring). ``neck``: the apex tube's start; ``body_start``:
    the body tube's start; ``lead``: the initial direction out of the neck; ``course_dir``: the general
    course (unit, about +x of P)."""
    duct_side = 1.0 if rng.uniform() < 0.5 else -1.0
    convention = "swapped" if rng.uniform() < swap_prob else "anatomical"
    apex_tree = APEX_TREES[int(rng.choice(3, p=[0.45, 0.2, 0.35]))]
    body_tree = BODY_TREES[int(rng.choice(3, p=[0.4, 0.25, 0.35]))]
    parallel = rng.uniform() < 0.35
    radius = {role: float(np.round(rng.uniform(0.0009, 0.0035), 6)) for role in ("apex", "body")}
    apex_side = duct_side if convention == "anatomical" else -duct_side
    spread_apex = apex_side * rng.uniform(0.004, 0.045)
    if parallel:   # the body tube's far end beside the apex tube's, on its own side of it
        spread_body = spread_apex - apex_side * rng.uniform(0.008, 0.022)
    else:
        spread_body = -apex_side * rng.uniform(0.008, 0.045)
    lines = {}
    for role, start, spread in (("apex", neck, spread_apex), ("body", body_start, spread_body)):
        reach = rng.uniform(0.070, 0.115)
        end = np.array([start[0] + reach, spread, rng.uniform(0.012, 0.070)])
        r = radius[role]
        wiggle = rng.uniform(0.0, 0.005)
        lead_role = lead if role == "apex" else 0.5 * lead + 0.5 * np.array([1.0, 0.0, 0.0])
        line = course(rng, start, lead_role, end, wiggle)
        check_tube(f"{role} tube", line, r)
        lines[role] = line
    sa, sb = arc_lengths(lines["apex"]), arc_lengths(lines["body"])
    gap = segment_distance(lines["apex"][sa > 0.012], lines["body"][sb > 0.012])
    if gap < radius["apex"] + radius["body"] + 0.001:
        raise Reject(f"tubes {gap * 1e3:.1f} mm apart")
    extras = []
    if apex_tree != "free":
        r_j = max(radius["apex"] * rng.uniform(1.0, 1.8), 0.0025)
        cbd = _cross_tube(rng, lines["apex"][-1], course_dir, [(lines["body"], radius["body"])], r_j, "junction")
        extras.append(("junction", cbd, r_j))
        if apex_tree == "junction_branch":
            top = cbd[-1] if cbd[-1][2] >= cbd[0][2] else cbd[0]
            back = top + np.array([-rng.uniform(0.03, 0.05), rng.uniform(-0.015, 0.015), rng.uniform(0.0, 0.02)])
            hep = _dense(top, back)
            if segment_distance(hep, lines["body"]) < radius["body"] + r_j + 0.0015 or \
                    segment_distance(hep, lines["apex"][sa < sa[-1] - 0.01]) < radius["apex"] + r_j + 0.0015:
                raise Reject("hepatic duct touches a cystic tube")
            extras.append(("hepatic_duct", hep, 0.8 * r_j))
    avoid = [(lines["apex"], radius["apex"])] + [(line, r) for _, line, r in extras]
    if body_tree == "parent":
        r_p = radius["body"] * rng.uniform(1.0, 1.6)
        extras.append(("parent_vessel", _cross_tube(rng, lines["body"][-1], course_dir, avoid, r_p, "parent vessel"),
                       r_p))
    elif body_tree == "branched":
        line = lines["body"]
        s = arc_lengths(line)
        s0 = min(0.5 * s[-1] + 0.030 + rng.uniform(0.005, 0.02), s[-1] - 0.006)
        p0 = point_at_arc_length(line, s0)
        t = point_at_arc_length(line, min(s0 + 0.004, s[-1])) - point_at_arc_length(line, s0 - 0.004)
        t /= np.linalg.norm(t)
        side = np.cross([0.0, 0.0, 1.0], t)
        side /= max(np.linalg.norm(side), 1e-9)
        ang = np.radians(rng.uniform(25.0, 60.0)) * (1.0 if rng.uniform() < 0.5 else -1.0)
        d = np.cos(ang) * t + np.sin(ang) * side + [0.0, 0.0, rng.uniform(-0.3, 0.3)]
        branch = _dense(p0, p0 + rng.uniform(0.02, 0.04) * d / np.linalg.norm(d))
        r_b = 0.8 * radius["body"]
        if any(segment_distance(branch, ln) < rr + r_b + 0.0015 for ln, rr in avoid) or \
                np.min(branch[:, 2]) - r_b < 0.003:
            raise Reject("side branch touches another tube or the table")
        extras.append(("side_branch", branch, r_b))
    duct_role = "apex" if convention == "anatomical" else "body"
    artery_role = "body" if duct_role == "apex" else "apex"
    structure = {"convention": convention, "duct_side": duct_side, "apex_tree": apex_tree,
                 "body_tree": body_tree, "parallel": bool(parallel),
                 "duct_tree": apex_tree if duct_role == "apex" else body_tree,
                 "artery_tree": body_tree if artery_role == "body" else apex_tree,
                 "diameters_mm": {"cystic_duct": round(2e3 * radius[duct_role], 2),
                                  "cystic_artery": round(2e3 * radius[artery_role], 2)}}
    return Tree({"cystic_duct": lines[duct_role], "cystic_artery": lines[artery_role]},
                {"cystic_duct": radius[duct_role], "cystic_artery": radius[artery_role]}, extras, structure)
