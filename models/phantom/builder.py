"""Procedural phantom builder: randomized cholecystectomy anatomy as triangle meshes in frame P.

Frame P (architecture.md): origin on the table below the gallbladder neck, +z up, +x along the
vessels' general course from the gallbladder neck towards the common bile duct (CBD).

What is built (all closed, outward-wound triangle meshes, metres, frame P):
- liver: a flattened ellipsoid behind/below the vessels, deformed by a smooth random displacement
  field (an injective map, so the surface cannot intersect itself);
- gallbladder: a pear (tapered ellipsoid) whose neck sits at about P (0, 0, 0.05); its pose follows
  the reference's neck rotation draws (kirurc-digest.md 8.2): z ~ U[0, 90] deg sets the body's
  azimuth (mapped to 180 +- 45 deg so the body points away from the vessels' +x course), y ~ U[-60, 60]
  deg its elevation (25 + y/2 deg, clamped to [5, 55] deg so it stays above the table), and x the roll
  about its axis (which also turns where the artery leaves the neck). The same angles steer the
  vessels' initial direction a little; their general course stays +x;
- cystic_duct, cystic_artery: closed tubes (end caps) around cubic B-spline centrelines leaving the
  neck, diameters U[2, 4] mm (synthetic) or 5 mm (phantom), 80-125 mm long;
- fat: 2-5 deformed blobs near the neck, near the CBD end, or under the vessels' target regions;
- other: the grasper (a 5 mm rod with two jaws clamping the gallbladder neck), the RCM ring (a torus
  around the trocar point, kind phantom) and 0-5 already placed clips at the clip fractions.

Geometry that fails a check (a vessel kinking tighter than 3 radii, vessels touching each other,
a vessel inside the liver or below the table, a target region hidden from above by fat, gallbladder
or grasper, or for kind phantom hidden from the bench camera) is not emitted: the builder retries with
the next sub-seed ``np.random.default_rng([seed, attempt])`` and raises PhantomError after
``max_attempts``.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import BSpline

from lapclip.models.phantom.config import PhantomBuilderConfig
from lapclip.models.phantom.mesh import (
    DECIMALS,
    DisplacementField,
    TriMesh,
    box,
    check_meshes,
    icosphere,
    merge,
    points_inside,
    ray_hits,
    torus,
    tube,
)
from lapclip.models.phantom.phantom import (
    TARGET_HALF_LENGTH,
    Phantom,
    PhantomError,
    PlacedClip,
    Vessel,
    centreline_arclength,
    load_phantom,
    min_curvature_radius,
    point_at_arclength,
    resample_polyline,
    write_phantom,
)

log = logging.getLogger(__name__)

GENERATOR_VERSION = "lapclip-phantom-builder/2"
KINDS = ("phantom", "synthetic")
# Centreline sample spacing, m.
CENTRELINE_SPACING = 0.002
# Vertices per ring of a vessel tube.
TUBE_SEGMENTS = 16


class _Reject(Exception):
    """One attempt's geometry failed a check (the message says which)."""


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _u(rng, lim):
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
class _Gallbladder:
    mesh: TriMesh
    R_PG: np.ndarray  # body frame: x from the neck towards the fundus
    p_PG: np.ndarray  # body frame origin = ellipsoid centre
    half_length: float
    radius: float
    flattening: float

    def cross_radius(self, x_local: float) -> float:
        u = np.clip((x_local + self.half_length) / (2.0 * self.half_length), 0.0, 1.0)
        ell = np.sqrt(max(0.0, 1.0 - (x_local / self.half_length) ** 2))
        return float(self.radius * ell * _taper(u))


def _taper(u):
    """Pear taper of the gallbladder cross-section: 0.35 at the neck, 1 from 65 % of its length."""
    w = np.clip(np.asarray(u, float) / 0.65, 0.0, 1.0)
    return 0.35 + 0.65 * (1.0 - (1.0 - w) ** 2)


def _blob(rng, semi_axes, R, p, amplitude, wavelength, level, name) -> TriMesh:
    """A deformed ellipsoid: unit sphere -> scaled -> rotated/placed -> smooth displacement."""
    m = icosphere(level)
    v = m.vertices * np.asarray(semi_axes)
    v = v @ np.asarray(R).T + p
    field = DisplacementField(rng, 4, amplitude, wavelength)
    v = v + field(v)
    return TriMesh(v, m.faces, name)


def _bspline_centreline(ctrl: np.ndarray) -> np.ndarray:
    """Clamped uniform cubic B-spline through ``ctrl`` (K, 3), resampled every CENTRELINE_SPACING."""
    k = len(ctrl)
    knots = np.concatenate([np.zeros(3), np.linspace(0.0, 1.0, k - 2), np.ones(3)])
    spline = BSpline(knots, ctrl, 3)
    return resample_polyline(spline(np.linspace(0.0, 1.0, 400)), CENTRELINE_SPACING)


def _attempt(seed: int, attempt: int, kind: str, cfg: PhantomBuilderConfig, n_clips: int | None) -> Phantom:
    rng = np.random.default_rng([seed, attempt])
    info: dict = {"attempts": attempt + 1}

    # --- neck pose (reference ranges, degrees) ---------------------------------------------
    z_deg = _u(rng, cfg.neck_z_deg)
    x_deg = _u(rng, cfg.neck_x_deg) + (z_deg / 90.0) * _u(rng, cfg.neck_x_extra_deg)
    y_deg = _u(rng, cfg.neck_y_deg)
    info["neck_rotation_rad"] = [round(float(np.radians(a)), 6) for a in (x_deg, y_deg, z_deg)]
    neck = np.asarray(cfg.neck_p_P, float) + rng.uniform(-0.003, 0.003, 3) * [1.0, 1.0, 0.5]

    # --- gallbladder -------------------------------------------------------------------------
    azimuth = np.pi + np.radians(z_deg - 45.0)
    elevation = np.radians(np.clip(25.0 + 0.5 * y_deg, 5.0, 55.0))
    roll = np.radians(x_deg)
    R_PG = _rot_z(azimuth) @ _rot_y(-elevation) @ _rot_x(roll)
    half_len = 0.5 * _u(rng, cfg.gallbladder_length)
    radius = _u(rng, cfg.gallbladder_radius)
    flat = _u(rng, (0.75, 0.95))
    x_neck = -half_len + 0.009  # body-frame x of the neck point (9 mm from the neck tip)
    p_PG = neck - R_PG @ np.array([x_neck, 0.0, 0.0])
    sph = icosphere(3)
    vloc = sph.vertices * [half_len, radius, radius * flat]
    vloc[:, 1:] *= _taper((vloc[:, :1] + half_len) / (2 * half_len))
    v = vloc @ R_PG.T + p_PG
    v = v + DisplacementField(rng, 4, 0.0015, (0.03, 0.08))(v)
    gb = _Gallbladder(TriMesh(v, sph.faces, "gallbladder"), R_PG, p_PG, half_len, radius, flat)

    # --- vessels -----------------------------------------------------------------------------
    if kind == "synthetic":
        radii = {name: round(0.5 * _u(rng, cfg.synthetic_diameter), DECIMALS)
                 for name in ("cystic_duct", "cystic_artery")}
    else:
        radii = {name: 0.5 * cfg.phantom_diameter for name in ("cystic_duct", "cystic_artery")}
    coin = rng.uniform()  # drawn in every version, so the other draws of a seed stay the same
    duct_side = float(np.sign(cfg.duct_side)) if cfg.duct_side else (1.0 if coin < 0.5 else -1.0)
    sides = {"cystic_duct": duct_side, "cystic_artery": -duct_side}
    parallel = cfg.parallel_prob > 0 and rng.uniform() < cfg.parallel_prob
    # Start points inside the neck: the duct at the neck point, the artery 9 mm further up the body
    # and rolled sideways with the neck.
    r_neck = gb.cross_radius(x_neck + 0.009)
    starts = {"cystic_duct": neck,
              "cystic_artery": p_PG + R_PG @ np.array([x_neck + 0.009, 0.55 * r_neck * sides["cystic_artery"]
                                                       * np.copysign(1.0, R_PG[1, 1]), 0.0])}
    t0_common = _rot_z(np.radians(0.4 * (z_deg - 45.0))) @ _rot_y(np.radians(-0.3 * y_deg)) @ [1.0, 0.0, 0.0]
    centrelines = {}
    spreads = {}
    for name in ("cystic_duct", "cystic_artery"):
        p0 = starts[name]
        r = radii[name]
        side = sides[name]
        t0 = _rot_z(np.radians(rng.uniform(-10.0, 10.0)) + side * np.radians(8.0)) @ t0_common
        reach = _u(rng, cfg.vessel_reach)
        spread = side * _u(rng, cfg.vessel_end_spread)
        if parallel and name == "cystic_artery":
            # Roughly parallel: the far end a few mm beside the duct's, on the artery's side.
            spread = spreads["cystic_duct"] + side * _u(rng, (0.004, 0.020))
        spreads[name] = spread
        z_end = _u(rng, cfg.vessel_end_height)
        k = np.arange(1, 6) / 5.0
        ctrl = np.empty((6, 3))
        ctrl[0] = p0
        ctrl[1:, 0] = p0[0] + reach * k
        ctrl[1:, 1] = spread * (3 * k ** 2 - 2 * k ** 3) + rng.normal(0.0, 0.003, 5) * (k < 1)
        ctrl[1:, 2] = p0[2] + (z_end - p0[2]) * k + rng.normal(0.0, 0.003, 5) * (k < 1)
        ctrl[1] = p0 + 0.018 * t0 / np.linalg.norm(t0)
        c = _bspline_centreline(ctrl)
        length = centreline_arclength(c)[-1]
        if not cfg.vessel_length_limits[0] <= length <= cfg.vessel_length_limits[1]:
            raise _Reject(f"{name} length {length * 1e3:.1f} mm")
        if min_curvature_radius(c) < max(3.0 * r, 0.006):
            raise _Reject(f"{name} kinks (curvature radius {min_curvature_radius(c) * 1e3:.1f} mm)")
        if np.min(c[:, 2]) - r < 0.004:
            raise _Reject(f"{name} touches the table")
        centrelines[name] = c
    if not points_inside(starts["cystic_artery"][None], gb.mesh)[0] or \
            not points_inside(starts["cystic_duct"][None], gb.mesh)[0]:
        raise _Reject("a vessel does not start inside the gallbladder neck")
    cd, ca = centrelines["cystic_duct"], centrelines["cystic_artery"]
    sd, sa = centreline_arclength(cd), centreline_arclength(ca)
    dmin = np.min(np.linalg.norm(cd[sd > 0.012][:, None] - ca[sa > 0.012][None], axis=-1))
    if dmin < radii["cystic_duct"] + radii["cystic_artery"] + cfg.min_vessel_gap:
        raise _Reject(f"vessels {dmin * 1e3:.1f} mm apart")
    vessels = {n: Vessel(n, np.round(c, DECIMALS), radii[n]) for n, c in centrelines.items()}
    targets = {n: _mid(v) for n, v in vessels.items()}

    # --- liver ---------------------------------------------------------------------------------
    scale = _u(rng, cfg.liver_scale) if cfg.liver_scale[0] != cfg.liver_scale[1] else cfg.liver_scale[0]
    liver = _blob(rng, tuple(scale * np.array([_u(rng, (0.12, 0.14)), _u(rng, (0.10, 0.13)),
                                               _u(rng, (0.030, 0.038))])),
                  _rot_z(np.radians(rng.uniform(-15.0, 15.0))),
                  np.array([_u(rng, (-0.045, -0.025)), _u(rng, (-0.01, 0.01)), -0.006]),
                  0.005, (0.06, 0.15), 4, "liver")
    for name, vsl in vessels.items():
        s = centreline_arclength(vsl)
        below = vsl.centreline[s > 0.015] - [0.0, 0.0, vsl.radius + 0.0005]
        if points_inside(below, liver).any():
            raise _Reject(f"{name} runs inside the liver")

    # --- fat -------------------------------------------------------------------------------------
    occluders = [gb.mesh]
    fat = []
    n_fat = int(rng.integers(cfg.fat_count[0], cfg.fat_count[1] + 1))
    checks = {n: _visibility_origins(v, targets[n]) for n, v in vessels.items()}
    camera = np.asarray(cfg.bench_camera_p_P, float) if kind == "phantom" else None
    for i in range(n_fat):
        for _retry in range(6):
            blob = _fat_blob(rng, vessels, targets, f"fat_{i}")
            if not any(_hidden(o, [blob], camera) for o in checks.values()):
                fat.append(blob)
                break
        else:
            raise _Reject(f"fat_{i} hides a target region")
    occluders += fat

    # --- bench items -----------------------------------------------------------------------------
    other = []
    bench: dict[str, list[str]] = {}
    if cfg.grasper and (cfg.grasper_prob >= 1.0 or rng.uniform() < cfg.grasper_prob):
        x_g = x_neck + 0.014
        q = gb.p_PG + gb.R_PG @ np.array([x_g, 0.0, 0.0])
        grasper = _grasper(rng, q, gb.R_PG[:, 0], gb.cross_radius(x_g))
        other.append(grasper)
        occluders.append(grasper)
        bench["grasper"] = [f"{grasper.name}.obj"]
    if kind in cfg.ring_kinds or (cfg.ring_prob > 0 and rng.uniform() < cfg.ring_prob):
        ring = torus(cfg.ring_radii[0], cfg.ring_radii[1], name="ring").transformed(
            np.eye(3), np.asarray(cfg.trocar_p_P, float))
        other.append(ring)
        bench["ring"] = ["ring.obj"]
    if cfg.support_rod_prob > 0 and rng.uniform() < cfg.support_rod_prob:
        n = int(rng.integers(cfg.support_rods[0], cfg.support_rods[1] + 1))
        rods = [_support_rod(rng, vessels, cfg.support_rod_radius, f"support_{i}") for i in range(n)]
        other += rods
        occluders += rods
    if cfg.junction_prob > 0 and rng.uniform() < cfg.junction_prob:
        junction = _junction_tube(rng, vessels, cfg.junction_radius)
        other.append(junction)
        occluders.append(junction)
    for name, origins in checks.items():
        if _hidden(origins, occluders, camera):
            raise _Reject(f"{name} target region hidden")

    if n_clips is None:
        n_clips = int(rng.integers(cfg.clip_count[0], cfg.clip_count[1] + 1))
    order = ["cystic_duct", "cystic_artery"]
    if rng.uniform() < 0.5:
        order.reverse()
    slots = [(v, f) for v in order for f in cfg.clip_fractions]
    clips = []
    for i, (vname, frac) in enumerate(slots[:n_clips]):
        mesh, X = _placed_clip(vessels[vname], frac, cfg, f"clip_{i}")
        other.append(mesh)
        clips.append(PlacedClip(vname, frac, X, f"clip_{i}.obj"))

    meshes = {"liver": [liver], "gallbladder": [gb.mesh], "fat": fat,
              "cystic_duct": [tube(vessels["cystic_duct"].centreline, vessels["cystic_duct"].radius,
                                   TUBE_SEGMENTS, "duct")],
              "cystic_artery": [tube(vessels["cystic_artery"].centreline, vessels["cystic_artery"].radius,
                                     TUBE_SEGMENTS, "artery")],
              "other": other}
    meshes = check_meshes(meshes, _Reject)
    return Phantom(meshes=meshes, vessels=vessels, target_centres=targets, seed=seed, kind=kind,
                   generator_version=GENERATOR_VERSION, clips=clips, bench=bench, info=info)


def _mid(v: Vessel) -> np.ndarray:
    s = centreline_arclength(v)
    return np.round(point_at_arclength(v, 0.5 * s[-1]), DECIMALS)


def _support_rod(rng, vessels: dict[str, Vessel], radius_range, name: str) -> TriMesh:
    """A thin straight rod from just under a vessel (20-90 % of its length) down to the table, leaning
    10-50 deg in a random direction (synthetic recipe; class other)."""
    v = vessels[str(rng.choice(sorted(vessels)))]
    s = centreline_arclength(v)
    r = _u(rng, radius_range)
    top = point_at_arclength(v, _u(rng, (0.2, 0.9)) * s[-1]) - np.array([0.0, 0.0, v.radius + r + 2e-4])
    lean, az = np.radians(_u(rng, (10.0, 50.0))), _u(rng, (0.0, 2 * np.pi))
    drop = max(top[2], 0.004)
    bottom = top + np.array([np.cos(az) * np.tan(lean) * drop, np.sin(az) * np.tan(lean) * drop, -drop])
    return tube(np.stack([top, bottom]), r, 10, name)


def _junction_tube(rng, vessels: dict[str, Vessel], radius_range) -> TriMesh:
    """A straight tube through both vessels' far ends, 10-30 mm beyond each (a common bile duct
    stand-in of the synthetic recipe; class other)."""
    a, b = (vessels[n].centreline[-1] for n in sorted(vessels))
    d = b - a
    if np.linalg.norm(d[:2]) < 1e-3:
        d = np.array([0.0, 1.0, 0.0])
    d = d / np.linalg.norm(d)
    ends = np.stack([a - _u(rng, (0.010, 0.030)) * d, b + _u(rng, (0.010, 0.030)) * d])
    return tube(ends, _u(rng, radius_range), 16, "junction")


def _visibility_origins(v: Vessel, target: np.ndarray) -> np.ndarray:
    """Points on the upper surface of the vessel over its target region (3 across, every 2 mm)."""
    s = centreline_arclength(v)
    st = float(np.argmin(np.linalg.norm(v.centreline - target, axis=1)))
    st = s[int(st)]
    c = v.centreline[np.abs(s - st) <= TARGET_HALF_LENGTH]
    t = np.gradient(c, axis=0)
    side = np.cross([0.0, 0.0, 1.0], t)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
    up = np.array([0.0, 0.0, 1.0])
    pts = [c + (v.radius + 2e-4) * up]
    for a in (-0.5, 0.5):
        pts.append(c + (v.radius + 2e-4) * (np.cos(a) * up + np.sin(a) * side))
    return np.concatenate(pts)


def _hidden(origins: np.ndarray, occluders: list[TriMesh], camera: np.ndarray | None) -> bool:
    """True when any origin's ray straight up (or, with a camera point, towards it) hits an occluder."""
    for m in occluders:
        if ray_hits(origins, np.array([0.0, 0.0, 1.0]), m).any():
            return True
        if camera is not None and ray_hits(origins, None, m, towards=camera).any():
            return True
    return False


def _fat_blob(rng, vessels: dict[str, Vessel], targets: dict[str, np.ndarray], name: str) -> TriMesh:
    """One fat blob: under a target region, or around a vessel's neck or CBD end."""
    vname = "cystic_duct" if rng.uniform() < 0.5 else "cystic_artery"
    v = vessels[vname]
    s = centreline_arclength(v)
    s_t = s[int(np.argmin(np.linalg.norm(v.centreline - targets[vname], axis=1)))]
    where = rng.choice(3)
    size = np.array([_u(rng, (0.008, 0.018)), _u(rng, (0.008, 0.018)), _u(rng, (0.004, 0.009))])
    if where == 0:  # under the target region
        sp = s_t + _u(rng, (-0.025, 0.025))
        p = point_at_arclength(v, sp)
        p = p - [0.0, 0.0, v.radius + size[2] + _u(rng, (0.0005, 0.002))]
        p = p + [0.0, _u(rng, (-0.004, 0.004)), 0.0]
    elif where == 1:  # around the start, next to the gallbladder neck
        sp = _u(rng, (0.0, max(0.002, s_t - TARGET_HALF_LENGTH - size[0] - 0.003)))
        p = point_at_arclength(v, sp) + [0.0, _u(rng, (-0.004, 0.004)), _u(rng, (-0.006, 0.0))]
    else:  # around the CBD end
        sp = _u(rng, (min(s[-1], s_t + TARGET_HALF_LENGTH + size[0] + 0.003), s[-1] + 0.01))
        p = point_at_arclength(v, min(sp, s[-1])) + [max(0.0, sp - s[-1]), _u(rng, (-0.004, 0.004)),
                                                     _u(rng, (-0.006, 0.0))]
    R = _rot_z(rng.uniform(0.0, np.pi))
    return _blob(rng, size, R, p, 0.0012, (0.01, 0.03), 2, name)


def _grasper(rng, q: np.ndarray, axis: np.ndarray, r_c: float) -> TriMesh:
    """A 5 mm grasper rod from up and behind (-x, -y of P), with two jaws clamping the gallbladder.

    Args:
        q: (3,) centre of the clamped gallbladder cross-section, P.
        axis: (3,) unit gallbladder axis (neck towards fundus) at q.
        r_c: cross-section radius there, m.
    """
    g = _rot_z(np.radians(rng.uniform(-30.0, 30.0))) @ np.array([-0.45, -0.45, 0.77])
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


def _unique_name(name: str, taken: set[str]) -> str:
    out, k = name, 1
    while out in taken:
        out, k = f"{name}_{k}", k + 1
    taken.add(out)
    return out


def add_bench_items(phantom: Phantom, *, seed: int = 0, ring: bool = True, grasper: bool = True,
                    n_clips: int = 0, config: PhantomBuilderConfig | None = None) -> Phantom:
    """A copy of a phantom with the bench items it lacks: RCM ring, grasper, placed clips (class 0).

    Meant for user phantoms (procedural ones already have them). The grasper clamps the gallbladder
    14 mm from the cystic duct's start, across the gallbladder's principal axis (skipped without a
    gallbladder mesh); the ring is centred on config.trocar_p_P; clips go at config.clip_fractions,
    duct first. Items already listed in ``phantom.bench`` are not added again.

    Args:
        phantom: the phantom (not modified).
        seed: seed of the grasper's random rod direction.
        ring, grasper: add these items.
        n_clips: number of placed clips to add (0..6).
        config: builder config (trocar point, ring radii, clip fractions).
    """
    cfg = config or PhantomBuilderConfig()
    rng = np.random.default_rng([seed, 7919])
    other = list(phantom.meshes.get("other", []))
    taken = {m.name for _, m in phantom.meshes_flat()}
    bench = {k: list(v) for k, v in phantom.bench.items()}
    clips = list(phantom.clips)
    if grasper and "grasper" not in bench and phantom.meshes.get("gallbladder"):
        gbv = np.concatenate([m.vertices for m in phantom.meshes["gallbladder"]])
        neck = phantom.vessels["cystic_duct"].centreline[0]
        centre = gbv.mean(axis=0)
        _, _, vt = np.linalg.svd(gbv - centre, full_matrices=False)
        axis = vt[0] if vt[0] @ (centre - neck) > 0 else -vt[0]
        x_neck = (neck - centre) @ axis
        q = centre + axis * (x_neck + 0.014)
        rel = gbv - centre
        along = rel @ axis
        near = np.abs(along - (x_neck + 0.014)) < 0.004
        if near.sum() >= 3:
            radial = rel[near] - np.outer(along[near], axis)
            r_c = float(np.median(np.linalg.norm(radial, axis=1)))
            m = _grasper(rng, q, axis, r_c)
            m.name = _unique_name("grasper", taken)
            other.append(m.rounded())
            bench["grasper"] = [f"{m.name}.obj"]
    if ring and "ring" not in bench:
        m = torus(cfg.ring_radii[0], cfg.ring_radii[1], name=_unique_name("ring", taken)).transformed(
            np.eye(3), np.asarray(cfg.trocar_p_P, float))
        other.append(m.rounded())
        bench["ring"] = [f"{m.name}.obj"]
    slots = [(v, f) for v in ("cystic_duct", "cystic_artery") for f in cfg.clip_fractions]
    for vname, frac in slots[:n_clips]:
        mesh, X = _placed_clip(phantom.vessels[vname], frac, cfg, _unique_name("clip", taken))
        other.append(mesh)
        clips.append(PlacedClip(vname, frac, X, f"{mesh.name}.obj"))
    meshes = dict(phantom.meshes)
    meshes["other"] = other
    return Phantom(meshes=meshes, vessels=phantom.vessels, target_centres=dict(phantom.target_centres),
                   seed=phantom.seed, kind=phantom.kind, generator_version=phantom.generator_version,
                   clips=clips, bench=bench, source_dir=phantom.source_dir, info=dict(phantom.info))


def _placed_clip(vessel: Vessel, fraction: float, cfg: PhantomBuilderConfig,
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
    s = centreline_arclength(vessel)
    sp = fraction * s[-1]
    p = point_at_arclength(vessel, sp)
    y = point_at_arclength(vessel, min(sp + 0.002, s[-1])) - point_at_arclength(vessel, max(sp - 0.002, 0.0))
    y /= np.linalg.norm(y)
    d = p - trocar_p_P
    z = d - (d @ y) * y
    z /= np.linalg.norm(z)
    X = np.eye(4)
    X[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    X[:3, 3] = p
    return np.round(X, DECIMALS)


def synthetic_wide_config() -> PhantomBuilderConfig:
    """The wide synthetic recipe for pre-training (issue 12): what real phantoms vary in.

    Either vessel on either side (coin), parallel (the artery's far end 4-20 mm beside the duct's, at
    its own height) or diverging courses, far ends from a few mm to
    ~45 mm from the axis, wall gaps down to 0.5 mm, far ends 12-60 mm above the table (level to
    steeply tilted courses), diameters 2-6 mm (the paper's 2-4 mm synthetic vessels and the phantom's
    5 mm tubes), gallbladders of 60-130 mm x 15-32 mm, livers of 0.8-1.3x the default size, the
    grasper in 80 % and the RCM ring in 50 % of the scenes, 1-4 thin support rods under the vessels in
    50 % and a junction tube across their far ends (a common bile duct stand-in) in 40 % (generator
    version 4), 0-5 placed clips. The in-plane direction
    of the whole course and a tilt of the phantom come from the scene pose (diagrams/generate.py).
    """
    return PhantomBuilderConfig(
        synthetic_diameter=[0.002, 0.006], duct_side=0.0, vessel_end_spread=[0.004, 0.045],
        vessel_end_height=[0.012, 0.060], vessel_reach=[0.080, 0.110], vessel_length_limits=[0.075, 0.135],
        min_vessel_gap=0.0005, parallel_prob=0.3, gallbladder_length=[0.06, 0.13],
        gallbladder_radius=[0.015, 0.032], liver_scale=[0.8, 1.3], grasper_prob=0.8, ring_prob=0.5,
        support_rod_prob=0.5, junction_prob=0.4, max_attempts=40)


def phantom_wide_config() -> PhantomBuilderConfig:
    """The wide recipe's anatomy as a bench phantom (``generate --kind phantom --family wide``).

    What synthetic_wide_config varies in the anatomy (parallel or diverging courses, far ends a few mm
    to ~45 mm from the axis, wall gaps from 0.5 mm, level to steep courses, gallbladders of 60-130 mm,
    livers of 0.8-1.3x, support rods, a junction tube, the grasper in 80 % of the scenes), but the
    phantom kind's 5 mm tubes, RCM ring and bench camera, and the duct towards +y as in our phantoms
    (so the duct/artery convention of the 7-label training data stays one). For training the network on
    the task that transfers: telling the two vessels from everything else at the bench, wherever they run.
    """
    return dataclasses.replace(synthetic_wide_config(), duct_side=1.0)


def build_phantom(seed: int, kind: str = "phantom", out_dir: Path | None = None, *,
                  config: PhantomBuilderConfig | None = None, n_clips: int | None = None) -> Phantom:
    """Build a random phantom (deterministic per seed and kind).

    Args:
        seed: non-negative integer seed; attempt k uses ``np.random.default_rng([seed, k])``.
        kind: "phantom" (5 mm vessels, RCM ring) or "synthetic" (2-4 mm vessels, no ring).
        out_dir: if given, the phantom is written there (phantom.json + OBJ) and read back through
            load_phantom, so built and user phantoms take the same path.
        config: builder ranges (defaults: PhantomBuilderConfig()).
        n_clips: number of already placed clips (0-6); None draws from config.clip_count.
    Returns:
        the Phantom (meshes and centrelines in P, metres).
    Raises:
        PhantomError: bad arguments, or no valid geometry within config.max_attempts sub-seeds.
    """
    if kind not in KINDS:
        raise PhantomError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise PhantomError(f"seed must be a non-negative integer, got {seed!r}")
    cfg = config or PhantomBuilderConfig()
    if n_clips is not None and not 0 <= n_clips <= 2 * len(cfg.clip_fractions):
        raise PhantomError(f"n_clips must be in 0..{2 * len(cfg.clip_fractions)}, got {n_clips}")
    reasons = []
    for attempt in range(cfg.max_attempts):
        try:
            phantom = _attempt(int(seed), attempt, kind, cfg, n_clips)
            break
        except _Reject as e:
            reasons.append(str(e))
            log.debug("phantom seed %d attempt %d rejected: %s", seed, attempt, e)
    else:
        raise PhantomError(f"no valid {kind} phantom for seed {seed} in {cfg.max_attempts} attempts "
                           f"(last: {reasons[-1]})")
    if out_dir is not None:
        write_phantom(phantom, Path(out_dir))
        phantom = load_phantom(Path(out_dir))
    return phantom
