"""Organs of the phantom grammar, as implicit surfaces (implicit.py) in frame P (m).

- gallbladder: a chain of 4-5 metaballs along a bowed axis, growing from the neck to the fundus, with
  smoothed noise; the axis leaves the neck in any direction away from the vessels' course (azimuth within
  110 deg of -x, so beside the vessels on either side or behind them; elevation -10..60 deg);
- liver: 3-6 flattened metaballs with noise; where it lies relative to the gallbladder is the draw's
  ``liver`` mode: ``bed`` (the gallbladder lies in it), ``behind``, ``beside`` (on the side away from the
  gallbladder), ``apart`` (well away: the two do not touch) or ``none``;
- fat: 0-5 small clusters of 1-3 balls at the neck, at the vessels' far ends, under a vessel or on the liver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lapclip.models.phantom.grammar.implicit import Ball, ImplicitField, blob_chain, random_rotation, star_mesh
from lapclip.models.phantom.grammar.vessels import Reject
from lapclip.models.phantom.mesh import TriMesh, points_inside
from lapclip.systems.geometry import point_at_arc_length, rot_z

LIVER_MODES = ("bed", "behind", "beside", "apart", "none")


@dataclass
class GallbladderDraw:
    field: ImplicitField
    neck: np.ndarray          # the apex tube's start (inside the neck)
    body_start: np.ndarray    # the body tube's start (inside the body)
    axis: np.ndarray          # unit, neck -> fundus
    centre: np.ndarray
    lead: np.ndarray          # the apex tube's initial direction
    side: str                 # where the body lies seen along the course: "+y", "-y" or "behind"
    mesh: TriMesh | None = None

    def build_mesh(self) -> TriMesh:
        """The surface (star_mesh about ``centre``); raises Reject when a tube start is not inside it."""
        if self.mesh is None:
            self.mesh = star_mesh(self.field, self.centre, "gallbladder", level=4)
            if not points_inside(np.stack([self.neck, self.body_start]), self.mesh).all():
                raise Reject("a tube does not start inside the gallbladder")
        return self.mesh


def gallbladder(rng, neck: np.ndarray) -> GallbladderDraw:
    az = np.pi + np.radians(rng.uniform(-110.0, 110.0))
    el = np.radians(rng.uniform(-10.0, 60.0))
    axis = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    length = rng.uniform(0.055, 0.120)
    radius = rng.uniform(0.014, 0.030)
    n = int(rng.integers(4, 6))
    u = np.linspace(0.0, 1.0, n)
    perp = np.cross(axis, [0.0, 0.0, 1.0])
    if np.linalg.norm(perp) < 1e-6:
        perp = np.array([0.0, 1.0, 0.0])
    perp /= np.linalg.norm(perp)
    bow = rng.uniform(-0.15, 0.15) * length * np.sin(np.pi * u)
    lift = rng.uniform(-0.08, 0.12) * length * np.sin(np.pi * u)
    pts = neck[None] + (u * length)[:, None] * axis[None] + bow[:, None] * perp[None] + lift[:, None] * [0, 0, 1.0]
    neck_frac = rng.uniform(0.28, 0.45)
    radii = radius * (neck_frac + (1.0 - neck_frac) * np.sin(0.5 * np.pi * np.clip(u / 0.7, 0.0, 1.0)))
    radii[-1] *= rng.uniform(0.7, 0.95)
    balls = blob_chain(rng, pts, radii, flatten=rng.uniform(0.75, 1.0), jitter=0.12)
    balls[0].centre = balls[0].centre - 0.3 * radii[0] * axis   # the neck's tip a little beyond its ball
    field = ImplicitField(balls, rng, noise=rng.uniform(0.0, 0.12), wavelength=(0.02, 0.06))
    centre = pts[int(0.6 * (n - 1) + 0.5)]
    k = 1
    body_start = pts[k] + 0.35 * radii[k] * (perp if rng.uniform() < 0.5 else -perp) + [0.0, 0.0, 0.25 * radii[k]]
    lead = -axis + np.array([1.2, 0.0, 0.0])
    lead[2] = np.clip(lead[2], -0.4, 0.2)
    if np.linalg.norm(lead[:2]) < 1e-6:
        lead = np.array([1.0, 0.0, 0.0])
    lead /= np.linalg.norm(lead)
    mid = pts.mean(axis=0) - neck
    side = "behind" if abs(mid[1]) < 0.5 * abs(mid[0]) and mid[0] < 0 else ("+y" if mid[1] > 0 else "-y")
    neck_in = neck + 0.002 * axis
    if not field.inside(np.stack([neck_in, body_start, centre])).all():
        raise Reject("a tube does not start inside the gallbladder")
    return GallbladderDraw(field, neck_in, body_start, axis, centre, lead, side)


def liver(rng, gb: GallbladderDraw, mode: str) -> TriMesh | None:
    """The liver for ``mode`` (LIVER_MODES), or None for ``none``."""
    if mode == "none":
        return None
    scale = rng.uniform(0.8, 1.3)
    if mode == "bed":
        anchor = gb.centre + np.array([-0.035, 0.0, 0.012]) * scale
    elif mode == "behind":
        anchor = np.array([-rng.uniform(0.075, 0.11), rng.uniform(-0.03, 0.03), rng.uniform(-0.005, 0.02)])
    elif mode == "beside":
        s = -1.0 if gb.side == "+y" else (1.0 if gb.side == "-y" else (1.0 if rng.uniform() < 0.5 else -1.0))
        anchor = np.array([-rng.uniform(0.02, 0.06), s * rng.uniform(0.085, 0.11), rng.uniform(-0.005, 0.015)])
    else:  # apart
        anchor = gb.centre + np.array([-rng.uniform(0.09, 0.13), rng.uniform(-0.04, 0.04), 0.0])
        anchor[2] = rng.uniform(-0.01, 0.01)
    yaw = rng.uniform(0.0, 2.0 * np.pi)
    n = int(rng.integers(3, 7))
    balls = []
    for _ in range(n):
        off = rot_z(yaw) @ (np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.035, 0.035), 0.0]) * scale)
        semi = np.array([rng.uniform(0.04, 0.07), rng.uniform(0.03, 0.055), rng.uniform(0.015, 0.03)]) * scale
        balls.append(Ball(anchor + off, rot_z(yaw + rng.uniform(-0.6, 0.6)), semi, rng.uniform(0.8, 1.2)))
    field = ImplicitField(balls, rng, noise=rng.uniform(0.0, 0.15), wavelength=(0.03, 0.10))
    weights = np.array([b.weight for b in balls])
    centre = np.average([b.centre for b in balls], axis=0, weights=weights)
    if not field.inside(centre[None])[0]:
        centre = max((b.centre for b in balls), key=lambda c: field(c[None])[0])
    mesh = star_mesh(field, centre, "liver", level=4)
    if mode == "apart" and points_inside(gb.build_mesh().vertices, mesh).any():
        raise Reject("the liver touches a gallbladder meant apart from it")
    return mesh


def fat_cluster(rng, where: str, lines: dict[str, np.ndarray], radii: dict[str, float], gb: GallbladderDraw,
                liver_mesh: TriMesh | None, name: str) -> TriMesh:
    """One fat cluster (1-3 balls of 4-12 mm) at ``where``: neck | end | under | liver."""
    vname = "cystic_duct" if rng.uniform() < 0.5 else "cystic_artery"
    line = lines[vname]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    size = rng.uniform(0.004, 0.012)
    if where == "neck":
        c = gb.neck + rng.normal(0.0, 0.006, 3) + [0.004, 0.0, -0.004]
    elif where == "end":
        c = line[-1] + rng.normal(0.0, 0.006, 3)
    elif where == "under":
        c = point_at_arc_length(line, rng.uniform(0.2, 0.8) * s[-1])
        c = c - [0.0, 0.0, radii[vname] + 0.8 * size + rng.uniform(0.0005, 0.002)]
    else:
        v = liver_mesh.vertices if liver_mesh is not None else gb.build_mesh().vertices
        top = v[v[:, 2] > np.quantile(v[:, 2], 0.8)]
        c = top[int(rng.integers(len(top)))].copy()
    balls = []
    for _ in range(int(rng.integers(1, 4))):
        semi = size * rng.uniform(0.6, 1.0, 3) * [1.0, 1.0, rng.uniform(0.5, 0.9)]
        balls.append(Ball(c + rng.normal(0.0, 0.4 * size, 3), random_rotation(rng), semi, 1.0))
    balls[0].centre = c
    field = ImplicitField(balls, rng, noise=rng.uniform(0.0, 0.1), wavelength=(0.006, 0.02))
    return star_mesh(field, c, name, level=3)
