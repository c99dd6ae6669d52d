"""The rodlet phantom family: an independent recipe, the transfer test set that no training set uses.

Why a second family: a user's phantom is never one our generator made, so perception is judged on
phantoms of a recipe that shares nothing with :mod:`lapclip.models.phantom.builder` but the frame and
the format (docs/architecture.md). What differs, structurally:

=====================  ==========================================  ==========================================
part                   procedural builder (training)               rodlet family (test only)
=====================  ==========================================  ==========================================
liver                  displaced ellipsoid behind the neck         superelliptic lens (heightfield top, flat
                                                                   base) beside and behind, with bumps
gallbladder            tapered pear ellipsoid                      bent spindle of revolution (tube with a
                                                                   sine-power profile)
vessel centrelines     cubic B-spline, ends spread apart           centripetal Catmull-Rom through rodlet
                                                                   supports; sag and converging courses
arrangement            duct towards +y, artery towards -y          artery towards +y, duct towards -y, and
                                                                   the duct joins a common bile duct
common bile duct       none                                        a 8 mm tube across the far ends (class 0)
supports               none                                        2 angled 3 mm rodlets under each vessel
fat                    deformed blobs at neck / CBD / under target flattened pads lying on the liver top
course direction       +x of P, +-10 deg                           +x of P, the CBD yawed +-20 deg
=====================  ==========================================  ==========================================

The bench items (RCM ring, grasper, placed clips) come from ``add_bench_items`` as for any user
phantom. Vessels are the phantom's 5 mm silicone tubes. Deterministic per seed; a failed geometry
check retries with ``default_rng([seed, 'rodlet', attempt])``.
"""

from __future__ import annotations

import numpy as np

from lapclip.models.phantom.mesh import DECIMALS, TriMesh, check_meshes, hidden_from, icosphere, points_inside, tube
from lapclip.models.phantom.phantom import Phantom, Vessel, first_valid_attempt
from lapclip.systems.geometry import (
    TARGET_HALF_LENGTH_M,
    arc_length_middle,
    arc_lengths,
    min_curvature_radius,
    resample_polyline,
)

GENERATOR_VERSION = "lapclip-rodlet-family/1"
VESSEL_RADIUS = 0.0025
SPACING = 0.002
# Bench camera position in P (bench layout), m: the target regions must be visible from it.
BENCH_CAMERA_P = np.array([0.95, 0.25, 0.95])
MAX_ATTEMPTS = 40


class _Retry(Exception):
    pass


def _catmull_rom(points: np.ndarray, n_per: int = 60, alpha: float = 0.5) -> np.ndarray:
    """Centripetal Catmull-Rom curve through ``points`` (K, 3), ends extrapolated linearly."""
    p = np.asarray(points, float)
    ext = np.vstack([2 * p[0] - p[1], p, 2 * p[-1] - p[-2]])
    out = []
    for i in range(1, len(ext) - 2):
        p0, p1, p2, p3 = ext[i - 1:i + 3]
        t0 = 0.0
        t1 = t0 + np.linalg.norm(p1 - p0) ** alpha
        t2 = t1 + np.linalg.norm(p2 - p1) ** alpha
        t3 = t2 + np.linalg.norm(p3 - p2) ** alpha
        t = np.linspace(t1, t2, n_per, endpoint=False)[:, None]
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        out.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
    out.append(p[-1][None])
    return resample_polyline(np.vstack(out), spacing=SPACING, min_points=20)


class _Lens:
    """A superelliptic lens: outline |x/a|^p + |y/b|^p <= 1 (in its own yawed frame), flat base at
    z = base, top z = base + h (1 - rho^p)^0.6 + bumps (rho the superelliptic radius)."""

    def __init__(self, rng, centre, a, b, h, p, yaw, base=-0.004):
        self.c, self.a, self.b, self.h, self.p, self.yaw, self.base = np.asarray(centre, float), a, b, h, p, yaw, base
        self.bumps = [(rng.uniform(-0.7, 0.7, 2), rng.uniform(0.25, 0.5), rng.uniform(-0.25, 0.25) * h)
                      for _ in range(4)]

    def _local(self, xy):
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        d = xy - self.c[:2]
        return np.stack([(c * d[..., 0] + s * d[..., 1]) / self.a, (-s * d[..., 0] + c * d[..., 1]) / self.b], -1)

    def _rho(self, uv):
        return (np.abs(uv[..., 0]) ** self.p + np.abs(uv[..., 1]) ** self.p) ** (1.0 / self.p)

    def top(self, xy) -> np.ndarray:
        """Top height at points xy (..., 2); the base height outside the outline."""
        uv = self._local(np.asarray(xy, float))
        rho = np.minimum(self._rho(uv), 1.0)
        z = self.h * (1.0 - rho ** self.p) ** 0.6
        for centre, width, amp in self.bumps:
            z = z + amp * np.exp(-((uv - centre) ** 2).sum(-1) / width ** 2) * (1.0 - rho ** self.p)
        return self.base + np.maximum(z, 0.0)

    def mesh(self, n_rings: int = 14, n_seg: int = 48, name: str = "liver") -> TriMesh:
        th = np.linspace(0.0, 2 * np.pi, n_seg, endpoint=False)
        ct, st = np.cos(th), np.sin(th)
        # Superellipse outline direction for each angle (unit superelliptic radius).
        r_unit = 1.0 / (np.abs(ct) ** self.p + np.abs(st) ** self.p) ** (1.0 / self.p)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        rings = np.linspace(0.0, 1.0, n_rings + 1)[1:]
        verts = [np.r_[self.c[:2], 0.0]]
        for rr in rings:
            u, v = rr * r_unit * ct * self.a, rr * r_unit * st * self.b
            x, y = self.c[0] + c * u - s * v, self.c[1] + s * u + c * v
            verts.append(np.stack([x, y, np.zeros_like(x)], 1))
        top = np.vstack(verts)
        top[:, 2] = self.top(top[:, :2])
        top[-n_seg:, 2] = self.base + 1e-4  # rim: the top meets the base
        top[0, 2] = self.top(top[0, :2])
        bottom = top.copy()
        bottom[:, 2] = self.base
        nt = len(top)
        faces = []
        for j in range(n_seg):  # centre fan
            faces.append([0, 1 + j, 1 + (j + 1) % n_seg])
        for k in range(n_rings - 1):
            o0, o1 = 1 + k * n_seg, 1 + (k + 1) * n_seg
            for j in range(n_seg):
                j1 = (j + 1) % n_seg
                faces += [[o0 + j, o1 + j, o1 + j1], [o0 + j, o1 + j1, o0 + j1]]
        faces = np.array(faces)
        bottom_faces = faces[:, ::-1] + nt
        # Side wall between the top rim and the bottom rim (a thin band of height 1e-4).
        rim = 1 + (n_rings - 1) * n_seg
        wall = []
        for j in range(n_seg):
            j1 = (j + 1) % n_seg
            a, b2 = rim + j, rim + j1
            wall += [[a, a + nt, b2 + nt], [a, b2 + nt, b2]]
        v = np.vstack([top, bottom])
        f = np.vstack([faces, bottom_faces, np.array(wall)])
        m = TriMesh(v, f, name)
        if m.volume < 0:
            m = TriMesh(v, f[:, ::-1], name)
        return m


def _spindle(rng, neck, axis_dir, length, radius, name="gallbladder"):
    """A bent spindle of revolution from the neck apex along ``axis_dir``; returns (mesh, axis, radii)."""
    t = np.linspace(0.0, 1.0, 40)
    up = np.array([0.0, 0.0, 1.0])
    bend = rng.uniform(0.05, 0.15) * length
    axis = neck[None] + (t[:, None] * length) * axis_dir[None] + (bend * 4 * t * (1 - t))[:, None] * up
    power = rng.uniform(0.45, 0.7)
    skew = rng.uniform(0.35, 0.6)
    r = radius * np.sin(np.pi * np.clip(t, 0, 1)) ** power * (skew + (1 - skew) * t)
    r = np.maximum(r, 0.0008)
    return tube(axis, r, 24, name), axis, r


def _pad(rng, centre, size, yaw, name) -> TriMesh:
    """A flattened fat pad: an icosphere scaled to (sx, sy, sz), yawed, with a wavy rim."""
    m = icosphere(2)
    v = m.vertices * size
    ang = np.arctan2(v[:, 1], v[:, 0])
    v[:, :2] *= (1.0 + 0.12 * np.sin(3 * ang + rng.uniform(0, 2 * np.pi)))[:, None]
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return TriMesh(v @ R.T + centre, m.faces, name)


def _target_origins(line: np.ndarray, r: float) -> np.ndarray:
    s = arc_lengths(line)
    mid = 0.5 * s[-1]
    c = line[np.abs(s - mid) <= TARGET_HALF_LENGTH_M]
    return c + [0.0, 0.0, r + 2e-4]


def _attempt(seed: int, attempt: int) -> Phantom:
    rng = np.random.default_rng([int(seed), 0x70D1E7, attempt])
    r = VESSEL_RADIUS
    neck = np.array([rng.uniform(-0.004, 0.004), rng.uniform(-0.004, 0.004), rng.uniform(0.040, 0.052)])

    # Gallbladder: spindle pointing back (-x) and up from the neck.
    az = np.radians(rng.uniform(-35.0, 35.0))
    el = np.radians(rng.uniform(12.0, 35.0))
    axis_dir = np.array([-np.cos(el) * np.cos(az), -np.cos(el) * np.sin(az), np.sin(el)])
    length = rng.uniform(0.075, 0.105)
    radius = rng.uniform(0.016, 0.024)
    apex = neck - 0.012 * axis_dir
    gb, gb_axis, gb_r = _spindle(rng, apex, axis_dir, length, radius)

    # Common bile duct: across the far ends, yawed.
    x_cbd = rng.uniform(0.095, 0.118)
    yaw_cbd = np.radians(rng.uniform(-20.0, 20.0))
    z_cbd = rng.uniform(0.012, 0.020)
    cbd_dir = np.array([np.sin(yaw_cbd), np.cos(yaw_cbd), 0.0])
    cbd_c = np.array([x_cbd, 0.0, z_cbd])
    cbd_line = np.stack([cbd_c - 0.07 * cbd_dir, cbd_c + 0.07 * cbd_dir])
    cbd = tube(cbd_line, 0.004, 20, "cbd")

    # Vessels: duct from the neck to the CBD (on its -y side), artery from higher up the body (+y side).
    k_art = int(rng.integers(6, 10))
    n_art = np.cross(axis_dir, [0.0, 0.0, 1.0])
    n_art /= np.linalg.norm(n_art)
    if n_art[1] < 0:
        n_art = -n_art
    starts = {"cystic_duct": neck,
              "cystic_artery": gb_axis[k_art] + 0.5 * gb_r[k_art] * n_art}
    y_end_duct = -rng.uniform(0.004, 0.022)
    ends = {"cystic_duct": cbd_c + (y_end_duct / cbd_dir[1]) * cbd_dir,
            "cystic_artery": np.array([x_cbd - rng.uniform(0.004, 0.015), rng.uniform(0.012, 0.040),
                                       rng.uniform(0.018, 0.030)])}
    vessels, supports = {}, {}
    for name in ("cystic_duct", "cystic_artery"):
        p0, p3 = starts[name], ends[name]
        pts = [p0]
        sup = []
        for f in (0.33, 0.66):
            q = p0 + f * (p3 - p0)
            q = q + [rng.uniform(-0.004, 0.004), rng.uniform(-0.008, 0.008), rng.uniform(-0.004, 0.006)]
            q[2] = max(q[2], 0.012)
            pts.append(q)
            sup.append(q)
        pts.append(p3)
        line = _catmull_rom(np.array(pts))
        L = arc_lengths(line)[-1]
        if not 0.080 <= L <= 0.135:
            raise _Retry(f"{name} length {L * 1e3:.0f} mm")
        if min_curvature_radius(line) < 3 * r:
            raise _Retry(f"{name} kinks")
        if line[:, 2].min() - r < 0.004:
            raise _Retry(f"{name} touches the table")
        vessels[name] = Vessel(name, np.round(line, DECIMALS), r)
        supports[name] = sup
    if not points_inside(starts["cystic_artery"][None], gb)[0]:
        raise _Retry("artery does not start inside the gallbladder")
    cd, ca = vessels["cystic_duct"].centreline, vessels["cystic_artery"].centreline
    sd, sa = arc_lengths(cd), arc_lengths(ca)
    gap = np.min(np.linalg.norm(cd[sd > 0.015][:, None] - ca[sa > 0.015][None], axis=-1))
    if gap < 2 * r + 0.002:
        raise _Retry(f"vessels {gap * 1e3:.1f} mm apart")

    # Liver: a lens beside and behind (-x, -y).
    liver_geom = _Lens(rng, [rng.uniform(-0.075, -0.045), rng.uniform(-0.045, -0.015)],
                       rng.uniform(0.09, 0.125), rng.uniform(0.07, 0.10), rng.uniform(0.022, 0.036),
                       rng.uniform(2.4, 4.0), np.radians(rng.uniform(-25, 25)))
    for name, v in vessels.items():
        s = arc_lengths(v.centreline)
        c = v.centreline[s > 0.012]
        if np.any(c[:, 2] - r - 0.001 < liver_geom.top(c[:, :2])):
            raise _Retry(f"{name} runs into the liver")
    liver = liver_geom.mesh()

    # Rodlets: 3 mm rods from the table (or the liver top) to the underside of each support, angled.
    rods = []
    for name, sup in supports.items():
        for i, q in enumerate(sup):
            tilt = np.radians(rng.uniform(0.0, 30.0))
            heading = rng.uniform(0, 2 * np.pi)
            d = np.array([np.sin(tilt) * np.cos(heading), np.sin(tilt) * np.sin(heading), np.cos(tilt)])
            top = q - [0.0, 0.0, r + 0.0015]
            h = top[2] - max(float(liver_geom.top(top[None, :2])[0]), 0.0) + 0.002
            foot = top - d * h / max(d[2], 0.5)
            rods.append(tube(np.stack([foot, top]), 0.0015, 10, f"rodlet_{name.split('_')[1]}_{i}"))

    # Fat pads on the liver top near the neck and beside the vessels' ends.
    fat = []
    for i in range(int(rng.integers(2, 5))):
        for _ in range(8):
            xy = np.array([rng.uniform(-0.06, 0.02), rng.uniform(-0.05, 0.02)]) if i % 2 == 0 else \
                np.array([rng.uniform(0.09, 0.125), rng.uniform(-0.03, 0.045)])
            size = np.array([rng.uniform(0.008, 0.016), rng.uniform(0.006, 0.012), rng.uniform(0.003, 0.006)])
            z = float(liver_geom.top(xy[None])[0]) + 0.5 * size[2]
            pad = _pad(rng, np.r_[xy, max(z, 0.5 * size[2])], size, rng.uniform(0, np.pi), f"fat_{i}")
            if not any(hidden_from(_target_origins(v.centreline, r), [pad], BENCH_CAMERA_P)
                       for v in vessels.values()):
                fat.append(pad)
                break

    occluders = [gb, liver, cbd] + fat
    for name, v in vessels.items():
        if hidden_from(_target_origins(v.centreline, r), occluders, BENCH_CAMERA_P):
            raise _Retry(f"{name} target region hidden")

    meshes = {"liver": [liver], "gallbladder": [gb], "fat": fat,
              "cystic_duct": [tube(cd, r, 16, "duct")], "cystic_artery": [tube(ca, r, 16, "artery")],
              "other": [cbd] + rods}
    meshes = check_meshes(meshes, _Retry)
    targets = {name: np.round(arc_length_middle(v.centreline), DECIMALS) for name, v in vessels.items()}
    return Phantom(meshes=meshes, vessels=vessels, target_centres=targets, seed=int(seed), kind="phantom",
                   generator_version=GENERATOR_VERSION, info={"attempts": attempt + 1, "family": "rodlet"})


def build_rodlet_phantom(seed: int, *, n_clips: int | None = None) -> Phantom:
    """A phantom of the rodlet family (deterministic per seed), with ring, grasper and placed clips.

    Args:
        seed: non-negative integer.
        n_clips: placed clips (0-6); None draws 0-5 from the seed.
    Raises:
        PhantomError: bad seed, or no valid geometry in MAX_ATTEMPTS attempts.
    """
    from lapclip.models.phantom.builder import add_bench_items
    ph = first_valid_attempt("rodlet", seed, _attempt, _Retry, MAX_ATTEMPTS)
    if n_clips is None:
        n_clips = int(np.random.default_rng([int(seed), 0xC11F]).integers(0, 6))
    return add_bench_items(ph, seed=int(seed), n_clips=n_clips)
