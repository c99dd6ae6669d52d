"""The pieces a procedural phantom is assembled from (lapclip.models.phantom.builder), as meshes in frame P.

Frame P and units as docs/architecture.md "Frames and units" (metres, radians). Here: the clip body
(:func:`clip_mesh`) and a clip placed on a vessel (:func:`placed_clip`, :func:`placed_clip_pose`), the
gallbladder's pear (:class:`Gallbladder`, :func:`gallbladder_taper`), deformed blobs (liver, fat:
:func:`deformed_blob`, :func:`fat_blob`), the occluders of the wide recipe (:func:`support_rod`,
:func:`junction_tube`), the grasper (:func:`grasper_mesh`), and the visibility check of a target region
(:func:`visibility_origins`; the ray test is mesh.hidden_from). Every random draw comes from the ``rng`` passed in, in
a fixed order, so a phantom is the same for the same seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lapclip.models.phantom.config import PhantomBuilderConfig
from lapclip.models.phantom.mesh import DECIMALS, DisplacementField, TriMesh, box, icosphere, merge, tube
from lapclip.models.phantom.phantom import Vessel
from lapclip.systems.geometry import TARGET_HALF_LENGTH_M, arc_lengths, point_at_arc_length, rot_z


def uniform(rng, lim) -> float:
    """One draw of U[lim[0], lim[1]] from ``rng`` as a float."""
    return float(rng.uniform(lim[0], lim[1]))


def clip_mesh(width: float = 0.0065, length: float = 0.009, leg: float = 0.0008,
              depth: float = 0.0012, name: str = "clip") -> TriMesh:
    """A U-shaped clip body in its own frame (three closed boxes in one mesh).

    Frame: origin at the centre of the clip's opening (where the vessel sits, like the tip frame T),
    +x across the opening (the clip's ``width``, outer size), +y along the clipped vessel (the clip's
    ``depth``), +z along the legs towards their open ends; the legs span z in [-length/2, length/2]
    and the crown closes them at z = -length/2.

    Args:
        width: outer width across the opening, m (6.5 mm open; smaller for a closed clip).
        length: leg length, m.
        leg: leg thickness along x, m.
        depth: clip size along the vessel (y), m.
    """
    width = max(width, 2.0 * leg + 1e-4)
    x_leg = 0.5 * width - 0.5 * leg
    legs = [box((leg, depth, length)).transformed(np.eye(3), [sx * x_leg, 0.0, 0.0]) for sx in (-1, 1)]
    crown = box((width, depth, leg)).transformed(np.eye(3), [0.0, 0.0, -0.5 * length - 0.5 * leg])
    return merge(legs + [crown], name)


@dataclass
class Gallbladder:
    """A built gallbladder: its mesh, body frame in P and the shape parameters (m) of its pear."""

    mesh: TriMesh
    R_PG: np.ndarray  # body frame: x from the neck towards the fundus
    p_PG: np.ndarray  # body frame origin = ellipsoid centre
    half_length: float
    radius: float
    flattening: float

    def cross_radius(self, x_local: float) -> float:
        """Radius of the cross-section (m) at body-frame x ``x_local`` (m), flattening aside."""
        u = np.clip((x_local + self.half_length) / (2.0 * self.half_length), 0.0, 1.0)
        ell = np.sqrt(max(0.0, 1.0 - (x_local / self.half_length) ** 2))
        return float(self.radius * ell * gallbladder_taper(u))


def gallbladder_taper(u):
    """Pear taper of the gallbladder cross-section: 0.35 at the neck, 1 from 65 % of its length."""
    w = np.clip(np.asarray(u, float) / 0.65, 0.0, 1.0)
    return 0.35 + 0.65 * (1.0 - (1.0 - w) ** 2)


def deformed_blob(rng, semi_axes, R, p, amplitude, wavelength, level, name) -> TriMesh:
    """A deformed ellipsoid: unit sphere -> scaled -> rotated/placed -> smooth displacement."""
    m = icosphere(level)
    v = m.vertices * np.asarray(semi_axes)
    v = v @ np.asarray(R).T + p
    field = DisplacementField(rng, 4, amplitude, wavelength)
    v = v + field(v)
    return TriMesh(v, m.faces, name)


def support_rod(rng, vessels: dict[str, Vessel], radius_range, name: str) -> TriMesh:
    """A thin straight rod from just under a vessel (20-90 % of its length) down to the table, leaning
    10-50 deg in a random direction (synthetic recipe; class other)."""
    v = vessels[str(rng.choice(sorted(vessels)))]
    s = arc_lengths(v.centreline)
    r = uniform(rng, radius_range)
    top = point_at_arc_length(v.centreline, uniform(rng, (0.2, 0.9)) * s[-1])
    top = top - np.array([0.0, 0.0, v.radius + r + 2e-4])
    lean, az = np.radians(uniform(rng, (10.0, 50.0))), uniform(rng, (0.0, 2 * np.pi))
    drop = max(top[2], 0.004)
    bottom = top + np.array([np.cos(az) * np.tan(lean) * drop, np.sin(az) * np.tan(lean) * drop, -drop])
    return tube(np.stack([top, bottom]), r, 10, name)


def junction_tube(rng, vessels: dict[str, Vessel], radius_range) -> TriMesh:
    """A straight tube through both vessels' far ends, 10-30 mm beyond each (a common bile duct
    stand-in of the synthetic recipe; class other)."""
    a, b = (vessels[n].centreline[-1] for n in sorted(vessels))
    d = b - a
    if np.linalg.norm(d[:2]) < 1e-3:
        d = np.array([0.0, 1.0, 0.0])
    d = d / np.linalg.norm(d)
    ends = np.stack([a - uniform(rng, (0.010, 0.030)) * d, b + uniform(rng, (0.010, 0.030)) * d])
    return tube(ends, uniform(rng, radius_range), 16, "junction")


def visibility_origins(v: Vessel, target: np.ndarray) -> np.ndarray:
    """Points on the upper surface of the vessel over its target region (3 across, every 2 mm)."""
    s = arc_lengths(v.centreline)
    st = float(np.argmin(np.linalg.norm(v.centreline - target, axis=1)))
    st = s[int(st)]
    c = v.centreline[np.abs(s - st) <= TARGET_HALF_LENGTH_M]
    t = np.gradient(c, axis=0)
    side = np.cross([0.0, 0.0, 1.0], t)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
    up = np.array([0.0, 0.0, 1.0])
    pts = [c + (v.radius + 2e-4) * up]
    for a in (-0.5, 0.5):
        pts.append(c + (v.radius + 2e-4) * (np.cos(a) * up + np.sin(a) * side))
    return np.concatenate(pts)


def fat_blob(rng, vessels: dict[str, Vessel], targets: dict[str, np.ndarray], name: str) -> TriMesh:
    """One fat blob: under a target region, or around a vessel's neck or CBD end."""
    vname = "cystic_duct" if rng.uniform() < 0.5 else "cystic_artery"
    v = vessels[vname]
    s = arc_lengths(v.centreline)
    s_t = s[int(np.argmin(np.linalg.norm(v.centreline - targets[vname], axis=1)))]
    where = rng.choice(3)
    size = np.array([uniform(rng, (0.008, 0.018)), uniform(rng, (0.008, 0.018)), uniform(rng, (0.004, 0.009))])
    if where == 0:  # under the target region
        sp = s_t + uniform(rng, (-0.025, 0.025))
        p = point_at_arc_length(v.centreline, sp)
        p = p - [0.0, 0.0, v.radius + size[2] + uniform(rng, (0.0005, 0.002))]
        p = p + [0.0, uniform(rng, (-0.004, 0.004)), 0.0]
    elif where == 1:  # around the start, next to the gallbladder neck
        sp = uniform(rng, (0.0, max(0.002, s_t - TARGET_HALF_LENGTH_M - size[0] - 0.003)))
        p = point_at_arc_length(v.centreline, sp) + [0.0, uniform(rng, (-0.004, 0.004)), uniform(rng, (-0.006, 0.0))]
    else:  # around the CBD end
        sp = uniform(rng, (min(s[-1], s_t + TARGET_HALF_LENGTH_M + size[0] + 0.003), s[-1] + 0.01))
        p = point_at_arc_length(v.centreline, min(sp, s[-1])) + [max(0.0, sp - s[-1]), uniform(rng, (-0.004, 0.004)),
                                                     uniform(rng, (-0.006, 0.0))]
    R = rot_z(rng.uniform(0.0, np.pi))
    return deformed_blob(rng, size, R, p, 0.0012, (0.01, 0.03), 2, name)


def grasper_mesh(rng, q: np.ndarray, axis: np.ndarray, r_c: float) -> TriMesh:
    """A 5 mm grasper rod from up and behind (-x, -y of P), with two jaws clamping the gallbladder.

    Args:
        q: (3,) centre of the clamped gallbladder cross-section, P.
        axis: (3,) unit gallbladder axis (neck towards fundus) at q.
        r_c: cross-section radius there, m.
    """
    g = rot_z(np.radians(rng.uniform(-30.0, 30.0))) @ np.array([-0.45, -0.45, 0.77])
    g /= np.linalg.norm(g)
    e = np.cross(axis, g)
    if np.linalg.norm(e) < 1e-6:
        e = np.cross([1.0, 0.0, 0.0], g)
    e /= np.linalg.norm(e)
    b = np.cross(g, e)
    R = np.stack([e, b, g], axis=1)  # jaw frame: x across the clamp, z along the rod
    hinge = q + g * (r_c + 0.004)
    rod = tube(np.stack([hinge, q + g * 0.26]), 0.0025, 12, "rod")
    jaw_len = r_c + 0.004 + 0.006
    jaws = [box((0.0015, 0.004, jaw_len)).transformed(R, hinge - g * 0.5 * jaw_len
                                                       + sx * e * (0.9 * r_c + 0.00075))
            for sx in (-1, 1)]
    return merge([rod] + jaws, "grasper")


def unique_name(name: str, taken: set[str]) -> str:
    """``name``, or ``name_1``, ``name_2`` ... the first not in ``taken``; added to ``taken``."""
    out, k = name, 1
    while out in taken:
        out, k = f"{name}_{k}", k + 1
    taken.add(out)
    return out


def placed_clip(vessel: Vessel, fraction: float, cfg: PhantomBuilderConfig,
                name: str) -> tuple[TriMesh, np.ndarray]:
    """A closed clip's mesh (in P) and pose X_PClip on a vessel: legs squeezed to 60 % of its diameter."""
    X = placed_clip_pose(vessel, fraction, np.asarray(cfg.trocar_p_P, float))
    mesh = clip_mesh(width=1.2 * vessel.radius + 0.0016, name=name).transformed(X[:3, :3], X[:3, 3])
    return mesh.rounded(), X


def placed_clip_pose(vessel: Vessel, fraction: float, trocar_p_P: np.ndarray) -> np.ndarray:
    """(4, 4) X_PClip of a clip at an arc-length fraction, applied from the trocar point.

    +y along the vessel (towards the CBD), +z the approach direction from the trocar made orthogonal
    to the vessel, +x = y x z (clip_mesh()'s frame).
    """
    c = vessel.centreline
    s = arc_lengths(c)
    sp = fraction * s[-1]
    p = point_at_arc_length(c, sp)
    y = point_at_arc_length(c, min(sp + 0.002, s[-1])) - point_at_arc_length(c, max(sp - 0.002, 0.0))
    y /= np.linalg.norm(y)
    d = p - trocar_p_P
    z = d - (d @ y) * y
    z /= np.linalg.norm(z)
    X = np.eye(4)
    X[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    X[:3, 3] = p
    return np.round(X, DECIMALS)
