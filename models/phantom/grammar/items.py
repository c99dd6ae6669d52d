"""What else a phantom grammar draw may show (all class 0, "other"), in frame P (m).

Each item is drawn independently (or, with probability ``bare``, none at all): supports under the vessels
(angled rods from the table, vertical pins, or a foam block), an RCM-like ring of any size and tilt above
the scene, a grasper clamping the gallbladder from any direction above, a retractor (a curved blade on a
shaft) lifting the liver or the gallbladder, and 0-5 placed clips on the cystic tubes.
"""

from __future__ import annotations

import numpy as np

from lapclip.models.phantom.mesh import TriMesh, box, merge, torus, tube
from lapclip.models.phantom.parts import clip_mesh, placed_clip_pose
from lapclip.models.phantom.phantom import Vessel
from lapclip.systems.geometry import arc_lengths, point_at_arc_length, rotation_minimizing_frames

SUPPORTS = ("rods", "pins", "block", "none")


def _frame(z: np.ndarray) -> np.ndarray:
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def ribbon(line: np.ndarray, width: float, thickness: float, name: str) -> TriMesh:
    """A closed flat strip (rectangular cross-section width x thickness) swept along a polyline."""
    t, n, b = rotation_minimizing_frames(line)
    corners = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]) * [width, thickness]
    ring = corners[None, :, 0, None] * n[:, None, :] + corners[None, :, 1, None] * b[:, None, :]
    m = len(line)
    verts = (line[:, None, :] + ring).reshape(-1, 3)
    i = np.arange(m - 1)[:, None] * 4
    j = np.arange(4)[None, :]
    a0, a1 = i + j, i + (j + 1) % 4
    side = np.concatenate([np.stack([a0, a1, a1 + 4], -1).reshape(-1, 3),
                           np.stack([a0, a1 + 4, a0 + 4], -1).reshape(-1, 3)])
    start, end = m * 4, m * 4 + 1
    jj = np.arange(4)
    last = (m - 1) * 4
    caps = np.concatenate([np.stack([np.full(4, start), (jj + 1) % 4, jj], 1),
                           np.stack([np.full(4, end), last + jj, last + (jj + 1) % 4], 1)])
    mesh = TriMesh(np.concatenate([verts, line[:1], line[-1:]]), np.concatenate([side, caps]), name)
    return mesh if mesh.volume > 0 else TriMesh(mesh.vertices, mesh.faces[:, ::-1], name)


def supports(rng, kind: str, vessels: dict[str, Vessel]) -> list[TriMesh]:
    out = []
    if kind == "none":
        return out
    for vi, v in enumerate(vessels.values()):
        s = arc_lengths(v.centreline)
        for k in range(int(rng.integers(1, 3))):
            p = point_at_arc_length(v.centreline, rng.uniform(0.2, 0.9) * s[-1])
            if kind == "rods":
                r = rng.uniform(0.001, 0.002)
                top = p - [0.0, 0.0, v.radius + r + 2e-4]
                lean, az = np.radians(rng.uniform(0.0, 45.0)), rng.uniform(0.0, 2.0 * np.pi)
                drop = max(top[2], 0.004)
                foot = top + [np.cos(az) * np.tan(lean) * drop, np.sin(az) * np.tan(lean) * drop, -drop]
                out.append(tube(np.stack([foot, top]), r, 10, f"support_{vi}_{k}"))
            elif kind == "pins":
                r = rng.uniform(0.0006, 0.0012)
                t = point_at_arc_length(v.centreline, min(s[-1], s[-1] * 0.5 + 0.01)) - v.centreline[0]
                side = np.cross([0.0, 0.0, 1.0], t)
                side /= max(np.linalg.norm(side), 1e-9)
                sgn = 1.0 if rng.uniform() < 0.5 else -1.0
                base = p + sgn * side * (v.radius + r + rng.uniform(0.0008, 0.002))
                top = base.copy()
                top[2] = p[2] + rng.uniform(0.0, 0.006)
                base[2] = 0.0
                out.append(tube(np.stack([base, top]), r, 8, f"pin_{vi}_{k}"))
            else:  # block: a foam block under the vessel, its top just below it
                size = np.array([rng.uniform(0.01, 0.025), rng.uniform(0.01, 0.025), 0.0])
                size[2] = max(p[2] - v.radius - 0.0005, 0.003)
                out.append(box(size, f"block_{vi}_{k}").transformed(np.eye(3), [p[0], p[1], 0.5 * size[2]]))
                break
    return out


def ring(rng, centre_P: np.ndarray) -> TriMesh:
    major, minor = rng.uniform(0.02, 0.045), rng.uniform(0.003, 0.008)
    tilt = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), 1.0])
    p = centre_P + np.array([rng.uniform(0.0, 0.10), rng.uniform(-0.05, 0.05), rng.uniform(0.13, 0.28)])
    return torus(major, minor, name="ring").transformed(_frame(tilt), p)


def grasper(rng, q: np.ndarray, axis: np.ndarray, r_c: float) -> TriMesh:
    """A rod of 4-6 mm from any direction above with two jaws across the gallbladder at ``q`` (its
    cross-section of radius ``r_c`` normal to ``axis``)."""
    az, el = rng.uniform(0.0, 2.0 * np.pi), np.radians(rng.uniform(35.0, 80.0))
    g = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    e = np.cross(axis, g)
    if np.linalg.norm(e) < 1e-6:
        e = np.cross([1.0, 0.0, 0.0], g)
    e /= np.linalg.norm(e)
    R = np.stack([e, np.cross(g, e), g], axis=1)
    hinge = q + g * (r_c + 0.004)
    rod = tube(np.stack([hinge, q + g * rng.uniform(0.15, 0.26)]), rng.uniform(0.002, 0.003), 12, "rod")
    jaw_len = r_c + 0.01
    jaws = [box((0.0015, 0.004, jaw_len)).transformed(R, hinge - g * 0.5 * jaw_len + sx * e * (0.9 * r_c + 0.00075))
            for sx in (-1, 1)]
    return merge([rod] + jaws, "grasper")


def retractor(rng, target: np.ndarray) -> TriMesh:
    """A curved blade (20-35 mm wide, 2 mm thick) under ``target`` (the edge it lifts) on a 5 mm shaft
    rising away at 40-70 deg."""
    az = rng.uniform(0.0, 2.0 * np.pi)
    d = np.array([np.cos(az), np.sin(az), 0.0])
    u = np.linspace(0.0, 1.0, 12)
    arc = target[None] - (0.02 * (u - 0.5))[:, None] * d[None] - (0.006 * np.sin(np.pi * u))[:, None] * [0, 0, 1.0]
    blade = ribbon(arc, rng.uniform(0.02, 0.035), 0.002, "blade")
    el = np.radians(rng.uniform(40.0, 70.0))
    up = np.cos(el) * d + np.sin(el) * np.array([0.0, 0.0, 1.0])
    shaft = tube(np.stack([arc[-1] + 0.002 * up, arc[-1] + 0.2 * up]), 0.0025, 12, "shaft")
    return merge([blade, shaft], "retractor")


def clips(rng, vessels: dict[str, Vessel], n: int,
          trocar_P: np.ndarray) -> list[tuple[TriMesh, str, float, np.ndarray]]:
    """``n`` closed clips (mesh, vessel, fraction, X_PClip) at random fractions 0.3-0.7 of the tubes."""
    out = []
    names = list(vessels)
    for i in range(n):
        v = vessels[names[int(rng.integers(2))]]
        frac = float(np.round(rng.uniform(0.3, 0.7), 3))
        if any(o[1] == v.name and abs(o[2] - frac) < 0.06 for o in out):
            continue
        X = placed_clip_pose(v, frac, trocar_P)
        mesh = clip_mesh(width=1.2 * v.radius + 0.0016, name=f"clip_{i}").transformed(X[:3, :3], X[:3, 3])
        out.append((mesh.rounded(), v.name, frac, X))
    return out
