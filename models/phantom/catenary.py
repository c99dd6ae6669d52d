"""The catenary phantom family: a test recipe of its own, for leave-one-family-out (never for training).

A bench phantom on a stand, as a phantom maker might hang one:

- stand (class 0): a 6 mm base plate, two posts and a crossbar across the vessels' far ends, into which both
  tubes are tied;
- liver: a superellipsoid with boxy exponents (a rounded block) behind the gallbladder, resting on the plate;
- gallbladder: a rounder, elongated superellipsoid lifted cranially by a hook (a 4 mm rod from above into its
  fundus), its neck at P's origin;
- cystic duct and artery: tubes hanging between the gallbladder and the crossbar as catenaries (sag 4-16 mm)
  with a sideways sway; this family's convention: the *artery* leaves the neck's tip, towards -y, 4-5 mm
  thick, the *duct* 2.4-3 mm leaves 9-12 mm up the body, towards +y;
- fat: 0-3 ellipsoidal beads at the crossbar or at the neck;
- the RCM ring, no grasper, 0-4 placed clips (add_bench_items).

Superellipsoids are meshed radially: the unit sphere's direction d goes to
``d (|d_x / a|^p + |d_y / b|^p + |d_z / c|^p)^(-1/p)``, a closed star-shaped surface for any exponent.
Deterministic per seed; a failed check retries with ``default_rng([seed, CATENARY_STREAM, attempt])``.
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
    resample_polyline,
    rot_y,
    rot_z,
)

GENERATOR_VERSION = "lapclip-catenary-family/1"
CATENARY_STREAM = 0xCA7E
MAX_ATTEMPTS = 40
PLATE = 0.006
BENCH_CAMERA_P = np.array([0.95, 0.25, 0.95])


class _Retry(Exception):
    pass


def superellipsoid(semi, p: float, R: np.ndarray, centre: np.ndarray, name: str, level: int = 4) -> TriMesh:
    """A superellipsoid of semi-axes ``semi`` and exponent ``p`` (2: an ellipsoid, larger: boxier), rotated by
    R and centred on ``centre``, meshed radially from the unit sphere."""
    sph = icosphere(level)
    d = sph.vertices
    a = np.asarray(semi, float)
    scale = (np.abs(d / a) ** p).sum(axis=1) ** (-1.0 / p)
    v = (d * scale[:, None]) @ np.asarray(R).T + centre
    return TriMesh(v, sph.faces.copy(), name)


def catenary(rng, a: np.ndarray, b: np.ndarray, sag: float, sway: float) -> np.ndarray:
    """A hanging curve from a to b: the chord, lowered by ``sag`` at the middle along a cosh profile, swayed
    sideways by ``sway`` (m), every 2 mm."""
    t = np.linspace(0.0, 1.0, 200)
    k = rng.uniform(1.0, 3.0)
    profile = (np.cosh(0.5 * k) - np.cosh(k * (t - 0.5))) / (np.cosh(0.5 * k) - 1.0)
    chord = b - a
    side = np.cross([0.0, 0.0, 1.0], chord)
    side /= max(np.linalg.norm(side), 1e-9)
    pts = a[None] + t[:, None] * chord[None] - (sag * profile)[:, None] * [0.0, 0.0, 1.0] \
        + (sway * np.sin(np.pi * t))[:, None] * side[None]
    return resample_polyline(pts, spacing=0.002, min_points=20)


def _surface(line: np.ndarray, r: float, skip: float) -> np.ndarray:
    c = line[arc_lengths(line) > skip]
    return np.concatenate([c + r * 1.05 * np.asarray(d) for d in ((0, 0, -1), (0, 1, 0), (0, -1, 0))])


def _target_origins(line: np.ndarray, r: float) -> np.ndarray:
    s = arc_lengths(line)
    return line[np.abs(s - 0.5 * s[-1]) <= 0.030] + [0.0, 0.0, r + 2e-4]


def _attempt(seed: int, attempt: int) -> Phantom:
    rng = np.random.default_rng([int(seed), CATENARY_STREAM, attempt])
    neck = np.array([0.0, 0.0, rng.uniform(0.045, 0.06)])
    # Gallbladder, lifted towards -x and up by the hook.
    el, az = np.radians(rng.uniform(30.0, 55.0)), np.radians(rng.uniform(-25.0, 25.0))
    axis = np.array([-np.cos(el) * np.cos(az), -np.cos(el) * np.sin(az), np.sin(el)])
    length, radius = rng.uniform(0.07, 0.10), rng.uniform(0.016, 0.024)
    R_gb = rot_z(np.pi + az) @ rot_y(-el)   # body x along ``axis``
    centre = neck + (0.5 * length - 0.006) * axis
    gb = superellipsoid((0.5 * length, radius, 0.85 * radius), rng.uniform(2.0, 2.6), R_gb, centre, "gallbladder")
    tip = centre + (0.5 * length - 0.004) * axis
    hook_dir = np.array([rng.uniform(-0.4, 0.0), rng.uniform(-0.2, 0.2), 1.0])
    hook = tube(np.stack([tip, tip + 0.2 * hook_dir / np.linalg.norm(hook_dir)]), 0.002, 12, "hook")
    # Stand: the crossbar at the far ends.
    x_bar, z_bar = rng.uniform(0.085, 0.105), rng.uniform(0.035, 0.06)
    r_bar = 0.003
    half = rng.uniform(0.045, 0.06)
    bar = tube(np.stack([[x_bar, -half, z_bar], [x_bar, half, z_bar]]), r_bar, 16, "crossbar")
    posts = [tube(np.stack([[x_bar, sy * half, PLATE], [x_bar, sy * half, z_bar + 0.004]]), 0.004, 14, f"post_{i}")
             for i, sy in enumerate((-1.0, 1.0))]
    plate = box((x_bar + 0.2, 0.24, PLATE), "plate").transformed(np.eye(3), [0.5 * x_bar - 0.09, 0.0, 0.5 * PLATE])
    # Vessels: the artery from the neck's tip (-y), the duct from higher up the body (+y).
    radii = {"cystic_artery": float(np.round(rng.uniform(0.0020, 0.0025), 6)),
             "cystic_duct": float(np.round(rng.uniform(0.0012, 0.0015), 6))}
    duct_start = neck + rng.uniform(0.009, 0.012) * axis + [0.0, 0.35 * radius, 0.0]
    if not points_inside(np.stack([neck, duct_start]), gb).all():
        raise _Retry("a tube does not start inside the gallbladder")
    ends = {"cystic_artery": np.array([x_bar, -rng.uniform(0.01, 0.03), z_bar]),
            "cystic_duct": np.array([x_bar, rng.uniform(0.012, 0.035), z_bar])}
    starts = {"cystic_artery": neck, "cystic_duct": duct_start}
    lines = {}
    for name in ("cystic_artery", "cystic_duct"):
        line = catenary(rng, starts[name], ends[name], rng.uniform(0.004, 0.016), rng.uniform(-0.004, 0.004))
        L = arc_lengths(line)[-1]
        if not 0.080 <= L <= 0.135:
            raise _Retry(f"{name} length {L * 1e3:.0f} mm")
        if min_curvature_radius(line) < max(3 * radii[name], 0.006):
            raise _Retry(f"{name} kinks")
        if line[:, 2].min() - radii[name] < PLATE + 0.004:
            raise _Retry(f"{name} touches the plate")
        if points_inside(_surface(line, radii[name], 0.015), gb).any():
            raise _Retry(f"{name} runs through the gallbladder")
        lines[name] = line
    sd, sa = arc_lengths(lines["cystic_duct"]), arc_lengths(lines["cystic_artery"])
    gap = np.min(np.linalg.norm(lines["cystic_duct"][sd > 0.012][:, None] - lines["cystic_artery"][sa > 0.012][None],
                                axis=-1))
    if gap < radii["cystic_duct"] + radii["cystic_artery"] + 0.0015:
        raise _Retry(f"tubes {gap * 1e3:.1f} mm apart")
    vessels = {n: Vessel(n, np.round(lines[n], DECIMALS), radii[n]) for n in ("cystic_duct", "cystic_artery")}
    # Liver: a rounded block behind, resting on the plate.
    semi = np.array([rng.uniform(0.06, 0.085), rng.uniform(0.06, 0.08), rng.uniform(0.018, 0.028)])
    liver_c = np.array([-rng.uniform(0.065, 0.095), rng.uniform(-0.02, 0.02), PLATE + semi[2] - 0.004])
    liver = superellipsoid(semi, rng.uniform(3.0, 6.0), rot_z(np.radians(rng.uniform(-20.0, 20.0))), liver_c, "liver")
    for name, v in vessels.items():
        if points_inside(_surface(v.centreline, v.radius, 0.015), liver).any():
            raise _Retry(f"{name} runs inside the liver")
    fat = []
    for i in range(int(rng.integers(0, 4))):
        if rng.uniform() < 0.5:
            c = np.array([x_bar, rng.uniform(-half + 0.008, half - 0.008), z_bar - rng.uniform(0.004, 0.008)])
        else:
            c = neck + [rng.uniform(0.0, 0.006), rng.uniform(-0.012, 0.012), -rng.uniform(0.006, 0.012)]
        size = np.array([rng.uniform(0.004, 0.008), rng.uniform(0.004, 0.008), rng.uniform(0.003, 0.006)])
        bead = superellipsoid(size, 2.0, rot_z(rng.uniform(0, np.pi)), c, f"fat_{i}", level=2)
        if not any(hidden_from(_target_origins(v.centreline, v.radius), [bead], BENCH_CAMERA_P)
                   or hidden_from(_target_origins(v.centreline, v.radius), [bead], None) for v in vessels.values()):
            fat.append(bead)
    occluders = [gb, hook, bar, liver] + posts + fat
    for name, v in vessels.items():
        o = _target_origins(v.centreline, v.radius)
        if hidden_from(o, occluders, None) or hidden_from(o, occluders, BENCH_CAMERA_P):
            raise _Retry(f"{name} target region hidden")
    return family_phantom("catenary", GENERATOR_VERSION, seed, attempt, liver=liver, gallbladder=gb, fat=fat,
                          vessels=vessels, radii=radii, other=[bar, hook, plate] + posts, reject=_Retry)


def build_catenary_phantom(seed: int, *, n_clips: int | None = None) -> Phantom:
    """A phantom of the catenary family (deterministic per seed), with the RCM ring and 0-4 placed clips.

    Raises:
        PhantomError: bad seed, or no valid geometry in MAX_ATTEMPTS attempts.
    """
    from lapclip.models.phantom.builder import add_bench_items
    ph = first_valid_attempt("catenary", seed, _attempt, _Retry, MAX_ATTEMPTS)
    if n_clips is None:
        n_clips = int(np.random.default_rng([int(seed), CATENARY_STREAM, 0xC1]).integers(0, 5))
    return add_bench_items(ph, seed=int(seed), ring=True, grasper=False, n_clips=n_clips)
