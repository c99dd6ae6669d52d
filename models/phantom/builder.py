"""Procedural phantom builder: randomized cholecystectomy anatomy as triangle meshes in frame P.

Frame P (docs/architecture.md): origin on the table below the gallbladder neck, +z up, +x along the
vessels' general course from the gallbladder neck towards the common bile duct (CBD).

What is built (all closed, outward-wound triangle meshes, metres, frame P):
- liver: a flattened ellipsoid behind/below the vessels, deformed by a smooth random displacement
  field (an injective map, so the surface cannot intersect itself);
- gallbladder: a pear (tapered ellipsoid) whose neck sits at about P (0, 0, 0.05); its pose follows
  the reference's neck rotation draws (docs/reference/seed-code.md "Synthetic scene randomization"): z ~ U[0, 90] deg
  sets the body's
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

This module draws the anatomy's arrangement and checks it (``build_phantom``), adds bench items to a user
phantom (``add_bench_items``) and holds the wide recipes; the meshes of the pieces are made in
:mod:`lapclip.models.phantom.parts`.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
from scipy.interpolate import BSpline

from lapclip.models.phantom.config import PhantomBuilderConfig
from lapclip.models.phantom.mesh import (
    DECIMALS,
    DisplacementField,
    TriMesh,
    check_meshes,
    hidden_from,
    icosphere,
    points_inside,
    torus,
    tube,
)
from lapclip.models.phantom.parts import (
    Gallbladder,
    deformed_blob,
    fat_blob,
    gallbladder_taper,
    grasper_mesh,
    junction_tube,
    placed_clip,
    support_rod,
    uniform,
    unique_name,
    visibility_origins,
)
from lapclip.models.phantom.phantom import Phantom, PhantomError, PlacedClip, Vessel, load_phantom, write_phantom
from lapclip.systems.geometry import (
    arc_length_middle,
    arc_lengths,
    min_curvature_radius,
    resample_polyline,
    rot_x,
    rot_y,
    rot_z,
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


def _bspline_centreline(ctrl: np.ndarray) -> np.ndarray:
    """Clamped uniform cubic B-spline through ``ctrl`` (K, 3), resampled every CENTRELINE_SPACING."""
    k = len(ctrl)
    knots = np.concatenate([np.zeros(3), np.linspace(0.0, 1.0, k - 2), np.ones(3)])
    spline = BSpline(knots, ctrl, 3)
    return resample_polyline(spline(np.linspace(0.0, 1.0, 400)), spacing=CENTRELINE_SPACING, min_points=20)


def _attempt(seed: int, attempt: int, kind: str, cfg: PhantomBuilderConfig, n_clips: int | None) -> Phantom:
    rng = np.random.default_rng([seed, attempt])
    info: dict = {"attempts": attempt + 1}

    # --- neck pose (reference ranges, degrees) ---------------------------------------------
    z_deg = uniform(rng, cfg.neck_z_deg)
    x_deg = uniform(rng, cfg.neck_x_deg) + (z_deg / 90.0) * uniform(rng, cfg.neck_x_extra_deg)
    y_deg = uniform(rng, cfg.neck_y_deg)
    info["neck_rotation_rad"] = [round(float(np.radians(a)), 6) for a in (x_deg, y_deg, z_deg)]
    neck = np.asarray(cfg.neck_p_P, float) + rng.uniform(-0.003, 0.003, 3) * [1.0, 1.0, 0.5]

    # --- gallbladder -------------------------------------------------------------------------
    azimuth = np.pi + np.radians(z_deg - 45.0)
    elevation = np.radians(np.clip(25.0 + 0.5 * y_deg, 5.0, 55.0))
    roll = np.radians(x_deg)
    R_PG = rot_z(azimuth) @ rot_y(-elevation) @ rot_x(roll)
    half_len = 0.5 * uniform(rng, cfg.gallbladder_length)
    radius = uniform(rng, cfg.gallbladder_radius)
    flat = uniform(rng, (0.75, 0.95))
    x_neck = -half_len + 0.009  # body-frame x of the neck point (9 mm from the neck tip)
    p_PG = neck - R_PG @ np.array([x_neck, 0.0, 0.0])
    sph = icosphere(3)
    vloc = sph.vertices * [half_len, radius, radius * flat]
    vloc[:, 1:] *= gallbladder_taper((vloc[:, :1] + half_len) / (2 * half_len))
    v = vloc @ R_PG.T + p_PG
    v = v + DisplacementField(rng, 4, 0.0015, (0.03, 0.08))(v)
    gb = Gallbladder(TriMesh(v, sph.faces, "gallbladder"), R_PG, p_PG, half_len, radius, flat)

    # --- vessels -----------------------------------------------------------------------------
    if kind == "synthetic":
        radii = {name: round(0.5 * uniform(rng, cfg.synthetic_diameter), DECIMALS)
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
    t0_common = rot_z(np.radians(0.4 * (z_deg - 45.0))) @ rot_y(np.radians(-0.3 * y_deg)) @ [1.0, 0.0, 0.0]
    centrelines = {}
    spreads = {}
    for name in ("cystic_duct", "cystic_artery"):
        p0 = starts[name]
        r = radii[name]
        side = sides[name]
        t0 = rot_z(np.radians(rng.uniform(-10.0, 10.0)) + side * np.radians(8.0)) @ t0_common
        reach = uniform(rng, cfg.vessel_reach)
        spread = side * uniform(rng, cfg.vessel_end_spread)
        if parallel and name == "cystic_artery":
            # Roughly parallel: the far end a few mm beside the duct's, on the artery's side.
            spread = spreads["cystic_duct"] + side * uniform(rng, (0.004, 0.020))
        spreads[name] = spread
        z_end = uniform(rng, cfg.vessel_end_height)
        k = np.arange(1, 6) / 5.0
        ctrl = np.empty((6, 3))
        ctrl[0] = p0
        ctrl[1:, 0] = p0[0] + reach * k
        ctrl[1:, 1] = spread * (3 * k ** 2 - 2 * k ** 3) + rng.normal(0.0, 0.003, 5) * (k < 1)
        ctrl[1:, 2] = p0[2] + (z_end - p0[2]) * k + rng.normal(0.0, 0.003, 5) * (k < 1)
        ctrl[1] = p0 + 0.018 * t0 / np.linalg.norm(t0)
        c = _bspline_centreline(ctrl)
        length = arc_lengths(c)[-1]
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
    sd, sa = arc_lengths(cd), arc_lengths(ca)
    dmin = np.min(np.linalg.norm(cd[sd > 0.012][:, None] - ca[sa > 0.012][None], axis=-1))
    if dmin < radii["cystic_duct"] + radii["cystic_artery"] + cfg.min_vessel_gap:
        raise _Reject(f"vessels {dmin * 1e3:.1f} mm apart")
    vessels = {n: Vessel(n, np.round(c, DECIMALS), radii[n]) for n, c in centrelines.items()}
    targets = {n: _mid(v) for n, v in vessels.items()}

    # --- liver ---------------------------------------------------------------------------------
    scale = uniform(rng, cfg.liver_scale) if cfg.liver_scale[0] != cfg.liver_scale[1] else cfg.liver_scale[0]
    liver = deformed_blob(rng, tuple(scale * np.array([uniform(rng, (0.12, 0.14)), uniform(rng, (0.10, 0.13)),
                                               uniform(rng, (0.030, 0.038))])),
                  rot_z(np.radians(rng.uniform(-15.0, 15.0))),
                  np.array([uniform(rng, (-0.045, -0.025)), uniform(rng, (-0.01, 0.01)), -0.006]),
                  0.005, (0.06, 0.15), 4, "liver")
    for name, vsl in vessels.items():
        s = arc_lengths(vsl.centreline)
        below = vsl.centreline[s > 0.015] - [0.0, 0.0, vsl.radius + 0.0005]
        if points_inside(below, liver).any():
            raise _Reject(f"{name} runs inside the liver")

    # --- fat -------------------------------------------------------------------------------------
    occluders = [gb.mesh]
    fat = []
    n_fat = int(rng.integers(cfg.fat_count[0], cfg.fat_count[1] + 1))
    checks = {n: visibility_origins(v, targets[n]) for n, v in vessels.items()}
    camera = np.asarray(cfg.bench_camera_p_P, float) if kind == "phantom" else None
    for i in range(n_fat):
        for _retry in range(6):
            blob = fat_blob(rng, vessels, targets, f"fat_{i}")
            if not any(hidden_from(o, [blob], camera) for o in checks.values()):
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
        grasper = grasper_mesh(rng, q, gb.R_PG[:, 0], gb.cross_radius(x_g))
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
        rods = [support_rod(rng, vessels, cfg.support_rod_radius, f"support_{i}") for i in range(n)]
        other += rods
        occluders += rods
    if cfg.junction_prob > 0 and rng.uniform() < cfg.junction_prob:
        junction = junction_tube(rng, vessels, cfg.junction_radius)
        other.append(junction)
        occluders.append(junction)
    for name, origins in checks.items():
        if hidden_from(origins, occluders, camera):
            raise _Reject(f"{name} target region hidden")

    if n_clips is None:
        n_clips = int(rng.integers(cfg.clip_count[0], cfg.clip_count[1] + 1))
    order = ["cystic_duct", "cystic_artery"]
    if rng.uniform() < 0.5:
        order.reverse()
    slots = [(v, f) for v in order for f in cfg.clip_fractions]
    clips = []
    for i, (vname, frac) in enumerate(slots[:n_clips]):
        mesh, X = placed_clip(vessels[vname], frac, cfg, f"clip_{i}")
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
    return np.round(arc_length_middle(v.centreline), DECIMALS)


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
            m = grasper_mesh(rng, q, axis, r_c)
            m.name = unique_name("grasper", taken)
            other.append(m.rounded())
            bench["grasper"] = [f"{m.name}.obj"]
    if ring and "ring" not in bench:
        m = torus(cfg.ring_radii[0], cfg.ring_radii[1], name=unique_name("ring", taken)).transformed(
            np.eye(3), np.asarray(cfg.trocar_p_P, float))
        other.append(m.rounded())
        bench["ring"] = [f"{m.name}.obj"]
    slots = [(v, f) for v in ("cystic_duct", "cystic_artery") for f in cfg.clip_fractions]
    for vname, frac in slots[:n_clips]:
        mesh, X = placed_clip(phantom.vessels[vname], frac, cfg, unique_name("clip", taken))
        other.append(mesh)
        clips.append(PlacedClip(vname, frac, X, f"{mesh.name}.obj"))
    meshes = dict(phantom.meshes)
    meshes["other"] = other
    return Phantom(meshes=meshes, vessels=phantom.vessels, target_centres=dict(phantom.target_centres),
                   seed=phantom.seed, kind=phantom.kind, generator_version=phantom.generator_version,
                   clips=clips, bench=bench, source_dir=phantom.source_dir, info=dict(phantom.info))


def synthetic_wide_config() -> PhantomBuilderConfig:
    """The wide synthetic recipe for pre-training: what real phantoms vary in.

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
