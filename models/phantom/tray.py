"""The tray phantom family: a test recipe of its own, for leave-one-family-out (never for training).

A bench phantom built in a shallow tray, as a phantom maker might cast one:

- tray (class 0): a 4 mm floor and 12-18 mm walls around the scene;
- liver: a cast heightfield, a sum of 4-7 Gaussian hills under a smooth window over a rectangle, on the
  tray floor (closed: top grid, flat bottom, a thin rim);
- gallbladder: a silicone bag lying on the liver: an ellipsoid whose underside slumps onto the terrain
  (each vertex of the lower half pushed up to the terrain, never past the upper half above it), its neck
  pointing along +x of P;
- cystic duct and artery: tubes draped over the terrain (a sine-sum path in the table plane, the height
  following the terrain a few mm above it, leaving the neck through a smoothstep), the duct from the neck's
  tip spreading towards -y and entering a common bile duct that lies on the tray floor across the course,
  the artery from 8-12 mm back on the bag towards +y ending free; duct 3.6-4.4 mm, artery 2.8-3.6 mm;
- staples (class 0): U-shaped wires over each tube outside its target region, pinning it to the liver;
- fat: 0-3 pads slumped onto the terrain beside the neck;
- no RCM ring and no grasper in view; 0-3 placed clips (add_bench_items).

Deterministic per seed; a failed check (tube length, kinks, tubes touching, a tube inside the liver, a
target region hidden from above or from the bench camera) retries with ``default_rng([seed, TRAY_STREAM,
attempt])``.
"""

from __future__ import annotations

import numpy as np

from lapclip.models.phantom.mesh import (
    DECIMALS,
    TriMesh,
    box,
    hidden_from,
    icosphere,
    points_inside,
    tube,
)
from lapclip.models.phantom.phantom import Phantom, Vessel, family_phantom, first_valid_attempt
from lapclip.systems.geometry import (
    arc_lengths,
    min_curvature_radius,
    point_at_arc_length,
    resample_polyline,
)

GENERATOR_VERSION = "lapclip-tray-family/1"
TRAY_STREAM = 0x7A4
MAX_ATTEMPTS = 40
FLOOR = 0.004
BENCH_CAMERA_P = np.array([0.95, 0.25, 0.95])


class _Retry(Exception):
    pass


class _Terrain:
    """z = FLOOR + 1 mm + window(x, y) * sum of Gaussian hills, over the rectangle [x0, x1] x [y0, y1]."""

    def __init__(self, rng, x0, x1, y0, y1):
        self.x0, self.x1, self.y0, self.y1 = x0, x1, y0, y1
        n = int(rng.integers(4, 8))
        self.c = np.stack([rng.uniform(x0 + 0.02, x1 - 0.01, n), rng.uniform(y0 + 0.02, y1 - 0.02, n)], 1)
        self.a = rng.uniform(0.010, 0.022, n)
        self.s = rng.uniform(0.025, 0.050, n)

    def __call__(self, xy) -> np.ndarray:
        xy = np.asarray(xy, float)
        u = np.clip((xy[..., 0] - self.x0) / (self.x1 - self.x0), 0.0, 1.0)
        v = np.clip((xy[..., 1] - self.y0) / (self.y1 - self.y0), 0.0, 1.0)
        win = (np.sin(np.pi * u) * np.sin(np.pi * v)) ** 0.35
        d2 = ((xy[..., None, :] - self.c) ** 2).sum(-1)
        hills = (self.a * np.exp(-d2 / (2.0 * self.s ** 2))).sum(-1)
        return FLOOR + 0.001 + win * hills

    def mesh(self, n: int = 40, name: str = "liver") -> TriMesh:
        xs, ys = np.linspace(self.x0, self.x1, n), np.linspace(self.y0, self.y1, n)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        top = np.stack([gx, gy, self(np.stack([gx, gy], -1))], -1).reshape(-1, 3)
        bottom = top.copy()
        bottom[:, 2] = FLOOR
        idx = np.arange(n * n).reshape(n, n)
        a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        top_f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        bot_f = top_f[:, ::-1] + n * n
        rim = np.concatenate([idx[:, 0], idx[-1, 1:], idx[::-1, -1][1:], idx[0, ::-1][1:-1]])  # a closed loop
        r0, r1 = rim, np.roll(rim, -1)
        side = np.concatenate([np.stack([r0, r0 + n * n, r1 + n * n], 1), np.stack([r0, r1 + n * n, r1], 1)])
        m = TriMesh(np.vstack([top, bottom]), np.concatenate([top_f, bot_f, side]), name)
        return m if m.volume > 0 else TriMesh(m.vertices, m.faces[:, ::-1], name)


def _slumped(rng, terrain: _Terrain, centre_xy, semi, yaw, name) -> tuple[TriMesh, float]:
    """An ellipsoid (semi-axes (a, b, c)) yawed about z, resting on the terrain with its lower half slumped
    onto it. Returns the mesh and its centre height."""
    sph = icosphere(3)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    local = sph.vertices * semi
    v = local @ R.T
    v[:, :2] += centre_xy
    under = terrain(v[:, :2])
    cz = float(np.max(terrain(np.asarray(centre_xy)[None]))) + 0.6 * semi[2]
    v[:, 2] = cz + local[:, 2]
    lower = local[:, 2] < 0
    mirror = 2.0 * cz - v[:, 2] - 0.002   # the upper surface over the same point, less 2 mm
    v[lower, 2] = np.minimum(np.maximum(v[lower, 2], under[lower] + 0.001), mirror[lower])
    return TriMesh(v, sph.faces.copy(), name), cz


def _draped(rng, terrain: _Terrain, start: np.ndarray, reach: float, spread: float, r: float, z_end: float | None):
    """A tube centreline from ``start`` along +x to x + reach, its course in the table plane a sine sum
    ending at y = spread, its height following the terrain r + 1.5-4 mm above it after a smoothstep from
    the start's height (to ``z_end`` over the last 40 mm when given)."""
    x = start[0] + np.linspace(0.0, reach, 160)
    u = (x - start[0]) / reach
    y = start[1] + (spread - start[1]) * (3 * u ** 2 - 2 * u ** 3)
    for _ in range(2):
        y = y + rng.uniform(-0.004, 0.004) * np.sin(np.pi * u * rng.integers(1, 3)) * np.sin(np.pi * u)
    lift = r + rng.uniform(0.0015, 0.004)
    raw = terrain(np.stack([x, y], 1)) + lift
    ground = raw
    for _ in range(4):   # a smooth upper envelope of the terrain along the path
        ground = np.convolve(np.pad(np.maximum(ground, raw), 20, mode="edge"), np.ones(41) / 41, mode="valid")
    # Leave the start's height on a cosine ramp long enough for a 12 mm curvature radius.
    drop = abs(start[2] - ground[0])
    ramp = np.clip(np.sqrt(np.pi ** 2 * drop * 0.012 / 2.0), 0.2 * reach, 0.6 * reach)
    w = 0.5 - 0.5 * np.cos(np.pi * np.clip((x - start[0]) / ramp, 0.0, 1.0))
    z = (1 - w) * start[2] + w * ground
    if z_end is not None:
        e = np.clip((x - (x[-1] - 0.04)) / 0.04, 0.0, 1.0)
        e = 0.5 - 0.5 * np.cos(np.pi * e)
        z = (1 - e) * z + e * z_end
    return resample_polyline(np.stack([x, y, z], 1), spacing=0.002, min_points=20)


def _staple(line: np.ndarray, s: float, r: float, name: str) -> TriMesh:
    """A U-shaped wire (0.6 mm) over a tube at arc length ``s``, its legs down to the terrain's level."""
    p = point_at_arc_length(line, s)
    t = point_at_arc_length(line, s + 0.003) - point_at_arc_length(line, s - 0.003)
    side = np.cross([0.0, 0.0, 1.0], t)
    side /= np.linalg.norm(side)
    a = np.linspace(0.0, np.pi, 9)
    arc = p[None] + (r + 0.0012) * (np.cos(a)[:, None] * side[None] + np.sin(a)[:, None] * [0.0, 0.0, 1.0])
    legs = [arc[0] - [0.0, 0.0, r + 0.004]] + list(arc) + [arc[-1] - [0.0, 0.0, r + 0.004]]
    return tube(np.array(legs), 0.0006, 8, name)


def _target_origins(line: np.ndarray, r: float) -> np.ndarray:
    s = arc_lengths(line)
    return line[np.abs(s - 0.5 * s[-1]) <= 0.030] + [0.0, 0.0, r + 2e-4]


def _attempt(seed: int, attempt: int) -> Phantom:
    rng = np.random.default_rng([int(seed), TRAY_STREAM, attempt])
    terrain = _Terrain(rng, rng.uniform(-0.15, -0.12), rng.uniform(0.02, 0.06), rng.uniform(-0.11, -0.08),
                       rng.uniform(0.08, 0.11))
    liver = terrain.mesh()
    # Gallbladder: a bag on the terrain, its neck at P's origin (x, y), pointing +x.
    length, radius = rng.uniform(0.07, 0.10), rng.uniform(0.016, 0.022)
    yaw = np.radians(rng.uniform(-25.0, 25.0))
    axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    centre_xy = -(0.5 * length - 0.008) * axis[:2]
    gb, cz = _slumped(rng, terrain, centre_xy, np.array([0.5 * length, radius, 0.75 * radius]), yaw, "gallbladder")
    neck = np.array([0.0, 0.0, cz])
    art_start = np.array([*(-rng.uniform(0.008, 0.012) * axis[:2] + [0.0, 0.004]), cz + 0.3 * radius])
    if not points_inside(np.stack([neck, art_start]), gb).all():
        raise _Retry("a tube does not start inside the gallbladder")
    radii = {"cystic_duct": float(np.round(rng.uniform(0.0018, 0.0022), 6)),
             "cystic_artery": float(np.round(rng.uniform(0.0014, 0.0018), 6))}
    x_cbd = rng.uniform(0.075, 0.095)
    r_cbd = rng.uniform(0.004, 0.005)
    cbd_y = rng.uniform(-0.01, 0.01)
    lines = {"cystic_duct": _draped(rng, terrain, neck, x_cbd, -rng.uniform(0.008, 0.03) + cbd_y,
                                    radii["cystic_duct"], FLOOR + r_cbd),
             "cystic_artery": _draped(rng, terrain, art_start, rng.uniform(0.07, 0.095) - art_start[0],
                                      rng.uniform(0.015, 0.04), radii["cystic_artery"], None)}
    for name, line in lines.items():
        L = arc_lengths(line)[-1]
        if not 0.080 <= L <= 0.145:
            raise _Retry(f"{name} length {L * 1e3:.0f} mm")
        if min_curvature_radius(line) < max(3 * radii[name], 0.006):
            raise _Retry(f"{name} kinks")
    sd, sa = arc_lengths(lines["cystic_duct"]), arc_lengths(lines["cystic_artery"])
    gap = np.min(np.linalg.norm(lines["cystic_duct"][sd > 0.012][:, None] - lines["cystic_artery"][sa > 0.012][None],
                                axis=-1))
    if gap < radii["cystic_duct"] + radii["cystic_artery"] + 0.0015:
        raise _Retry(f"tubes {gap * 1e3:.1f} mm apart")
    vessels = {n: Vessel(n, np.round(c, DECIMALS), radii[n]) for n, c in lines.items()}
    duct_end = vessels["cystic_duct"].centreline[-1]
    cbd_line = np.stack([[duct_end[0] + 0.3 * r_cbd, duct_end[1] - rng.uniform(0.04, 0.06), FLOOR + r_cbd],
                         [duct_end[0] + 0.3 * r_cbd, duct_end[1] + rng.uniform(0.015, 0.02), FLOOR + r_cbd]])
    cbd = tube(resample_polyline(cbd_line, spacing=0.004), r_cbd, 20, "cbd")
    art = vessels["cystic_artery"].centreline
    cbd_pts = resample_polyline(cbd_line, spacing=0.002)
    if np.min(np.linalg.norm(art[:, None] - cbd_pts[None], axis=-1)) < radii["cystic_artery"] + r_cbd + 0.0015:
        raise _Retry("the artery touches the common bile duct")
    # Tray.
    x0, x1, y0, y1 = terrain.x0 - 0.012, max(x_cbd + 0.03, 0.13), -0.13, 0.12
    wall_h = rng.uniform(0.012, 0.018)
    tray = [box((x1 - x0, y1 - y0, FLOOR), "tray_floor").transformed(np.eye(3), [0.5 * (x0 + x1), 0.5 * (y0 + y1),
                                                                                  0.5 * FLOOR])]
    for i, (cx, cy, sx, sy) in enumerate(((x0, 0.5 * (y0 + y1), 0.004, y1 - y0), (x1, 0.5 * (y0 + y1), 0.004, y1 - y0),
                                          (0.5 * (x0 + x1), y0, x1 - x0 + 0.004, 0.004),
                                          (0.5 * (x0 + x1), y1, x1 - x0 + 0.004, 0.004))):
        tray.append(box((sx, sy, wall_h), f"tray_wall_{i}").transformed(np.eye(3), [cx, cy, 0.5 * wall_h]))
    staples = []
    for name, v in vessels.items():
        s = arc_lengths(v.centreline)
        for k, sk in enumerate((rng.uniform(0.008, 0.016), s[-1] - rng.uniform(0.008, 0.016))):
            on_liver = terrain(point_at_arc_length(v.centreline, sk)[None, :2])[0] > FLOOR + 0.004
            if abs(sk - 0.5 * s[-1]) > 0.034 and on_liver:
                staples.append(_staple(v.centreline, sk, v.radius, f"staple_{name.split('_')[1]}_{k}"))
    fat = []
    for i in range(int(rng.integers(0, 4))):
        xy = np.array([rng.uniform(-0.03, 0.0), rng.choice([-1.0, 1.0]) * rng.uniform(0.02, 0.04)])
        pad, _ = _slumped(rng, terrain, xy, np.array([rng.uniform(0.006, 0.012), rng.uniform(0.005, 0.01),
                                                      rng.uniform(0.003, 0.005)]), rng.uniform(0, np.pi), f"fat_{i}")
        fat.append(pad)
    for name, v in vessels.items():
        c = v.centreline[arc_lengths(v.centreline) > 0.015]
        if np.any(c[:, 2] - v.radius - 0.0005 < terrain(c[:, :2])):
            raise _Retry(f"{name} runs into the liver")
        o = _target_origins(v.centreline, v.radius)
        occ = [gb, cbd] + fat + tray + staples
        if hidden_from(o, occ, None) or hidden_from(o, occ, BENCH_CAMERA_P):
            raise _Retry(f"{name} target region hidden")
    return family_phantom("tray", GENERATOR_VERSION, seed, attempt, liver=liver, gallbladder=gb, fat=fat,
                          vessels=vessels, radii=radii, other=[cbd] + tray + staples, reject=_Retry)


def build_tray_phantom(seed: int, *, n_clips: int | None = None) -> Phantom:
    """A phantom of the tray family (deterministic per seed): no ring, no grasper, 0-3 placed clips.

    Raises:
        PhantomError: bad seed, or no valid geometry in MAX_ATTEMPTS attempts.
    """
    from lapclip.models.phantom.builder import add_bench_items
    ph = first_valid_attempt("tray", seed, _attempt, _Retry, MAX_ATTEMPTS)
    if n_clips is None:
        n_clips = int(np.random.default_rng([int(seed), TRAY_STREAM, 0xC1]).integers(0, 4))
    return add_bench_items(ph, seed=int(seed), ring=False, grasper=False, n_clips=n_clips)
