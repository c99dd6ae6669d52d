"""The Phantom data model and its directory format (docs/architecture.md "User phantoms").

A phantom directory holds ``phantom.json`` and the mesh files it names (OBJ or PLY, metres, frame P)::

    {"format": "lapclip-phantom/1",
     "meshes": {"liver": ["liver.obj"], "gallbladder": ["gallbladder.obj"], "fat": ["fat_0.obj"],
                "cystic_duct": ["duct.obj"], "cystic_artery": ["artery.obj"], "other": ["grasper.obj"]},
     "vessels": {"cystic_duct": {"centreline": [[x, y, z], ...], "radius": 0.0025},
                 "cystic_artery": {"centreline": [[x, y, z], ...], "radius": 0.0025}},
     "target_centres": {"cystic_duct": [x, y, z], "cystic_artery": [x, y, z]},   # optional
     "seed": 7, "kind": "phantom", "generator_version": "lapclip-phantom-builder/2",  # optional
     "clips": [{"vessel": "cystic_duct", "fraction": 0.35, "mesh": "clip_0.obj",
                "X_PClip": [[4x4 row-major]]}],                                   # optional
     "bench": {"ring": ["ring.obj"], "grasper": ["grasper.obj"]}}                  # optional

Centrelines run from the gallbladder neck towards the common bile duct. ``target_centres`` defaults to
the arc-length middle of each centreline. ``clips`` and ``bench`` say which of the ``other`` meshes are
already placed clips, the RCM ring and the grasper (all class 0). Every phantom, built procedurally or
brought by a user, is read by :func:`load_phantom`, which validates it and raises :class:`PhantomError`
with one line naming the offending file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lapclip.models.phantom.mesh import DECIMALS, MeshError, TriMesh, check_mesh
from lapclip.models.phantom.mesh_io import read_mesh, write_obj
from lapclip.systems.geometry import (
    TARGET_HALF_LENGTH_M,
    TARGET_LENGTH_M,
    arc_length_middle,
    arc_lengths,
    project_onto_polyline,
)
from lapclip.systems.types import ARTERY_OTHER, BACKGROUND, DUCT_OTHER, FAT, GALLBLADDER, VESSELS

FORMAT = "lapclip-phantom/1"
JSON_NAME = "phantom.json"
# The mesh keys of phantom.json and the class id of each (the target classes 1/2 are assigned per
# point by arc length along the centreline, see Phantom.in_target_region).
MESH_KEYS = ("liver", "gallbladder", "fat", "cystic_duct", "cystic_artery", "other")
MESH_KEY_CLASS = {"liver": BACKGROUND, "gallbladder": GALLBLADDER, "fat": FAT,
                  "cystic_duct": DUCT_OTHER, "cystic_artery": ARTERY_OTHER, "other": BACKGROUND}
# A centreline must be at least this long to hold a target region (docs/architecture.md "Classes"), m.
MIN_CENTRELINE_LENGTH = TARGET_LENGTH_M
# Accepted vessel radius range, m.
RADIUS_RANGE = (0.0002, 0.01)
# How far (m) a centreline may leave its vessel mesh's bounding box before the loader rejects it.
CENTRELINE_TOLERANCE = 0.001


class PhantomError(ValueError):
    """A phantom directory or phantom data that cannot be used; the message names the file."""


def first_valid_attempt(family: str, seed, attempt_fn, retry: type[Exception], max_attempts: int):
    """``attempt_fn(seed, attempt)`` for attempt 0, 1, ... until one does not raise ``retry``: a family's
    seeded rejection sampling. Raises PhantomError for a bad seed or when every attempt was rejected."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise PhantomError(f"seed must be a non-negative integer, got {seed!r}")
    last = ""
    for attempt in range(max_attempts):
        try:
            return attempt_fn(int(seed), attempt)
        except retry as e:
            last = str(e)
    raise PhantomError(f"no valid {family} phantom for seed {seed} in {max_attempts} attempts (last: {last})")


def family_phantom(family: str, version: str, seed: int, attempt: int, *, liver, gallbladder, fat: list,
                   vessels: dict, radii: dict, other: list, reject: type[Exception]) -> Phantom:
    """The end of a family's attempt: the class meshes (vessel tubes from their centrelines), checked closed
    (``reject`` otherwise), and the Phantom with the vessels' arc-length middles as its target centres."""
    from lapclip.models.phantom.mesh import check_meshes, tube

    meshes = {"liver": [liver], "gallbladder": [gallbladder], "fat": list(fat),
              "cystic_duct": [tube(vessels["cystic_duct"].centreline, radii["cystic_duct"], 16, "duct")],
              "cystic_artery": [tube(vessels["cystic_artery"].centreline, radii["cystic_artery"], 16, "artery")],
              "other": list(other)}
    meshes = check_meshes(meshes, reject)
    targets = {n: np.round(arc_length_middle(v.centreline), DECIMALS) for n, v in vessels.items()}
    return Phantom(meshes=meshes, vessels=vessels, target_centres=targets, seed=int(seed), kind="phantom",
                   generator_version=version, info={"attempts": attempt + 1, "family": family})


@dataclass
class Vessel:
    """A vessel's true centreline and radius.

    Attributes:
        name: "cystic_duct" or "cystic_artery".
        centreline: (M, 3) float64 points in P, m, from the gallbladder neck towards the CBD.
        radius: tube radius, m.
    """

    name: str
    centreline: np.ndarray
    radius: float

    def __post_init__(self):
        self.centreline = np.asarray(self.centreline, dtype=np.float64).reshape(-1, 3)
        self.radius = float(self.radius)

    @property
    def length(self) -> float:
        return float(arc_lengths(self.centreline)[-1])


@dataclass
class PlacedClip:
    """An already placed clip (class 0) on a vessel.

    Attributes:
        vessel: which vessel it sits on.
        fraction: arc-length fraction along the vessel's centreline.
        X_PClip: (4, 4) homogeneous pose of the clip frame in P (clip_mesh()'s frame: +x across the
            clip's width, +y along the vessel, +z along the legs).
        mesh: file name of its mesh among the phantom's ``other`` meshes.
    """

    vessel: str
    fraction: float
    X_PClip: np.ndarray
    mesh: str


@dataclass
class Phantom:
    """Phantom geometry in frame P.

    Attributes:
        meshes: mesh key (MESH_KEYS) -> list of TriMesh (vertices (V, 3) float64 m in P, faces (F, 3)).
        vessels: vessel name -> Vessel.
        target_centres: vessel name -> (3,) target-region centre in P, on the centreline.
        seed: the builder's seed (None for a user phantom without one).
        kind: "phantom", "synthetic" or "user".
        generator_version: who made it.
        clips: already placed clips (their meshes are in ``meshes["other"]``).
        bench: bench item -> mesh names in ``meshes["other"]`` ("ring", "grasper").
        source_dir: the directory it was loaded from / written to, if any.
        info: builder facts (attempts, neck angles, ...), written to phantom.json under "info".
    """

    meshes: dict[str, list[TriMesh]]
    vessels: dict[str, Vessel]
    target_centres: dict[str, np.ndarray] = field(default_factory=dict)
    seed: int | None = None
    kind: str = "user"
    generator_version: str = ""
    clips: list[PlacedClip] = field(default_factory=list)
    bench: dict[str, list[str]] = field(default_factory=dict)
    source_dir: Path | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in self.vessels:
            if name not in self.target_centres or self.target_centres[name] is None:
                self.target_centres[name] = arc_length_middle(self.vessels[name].centreline)
            self.target_centres[name] = np.asarray(self.target_centres[name], float).reshape(3)

    # -- vessel helpers ----------------------------------------------------------------------

    def _vessel(self, vessel: str | Vessel) -> Vessel:
        return vessel if isinstance(vessel, Vessel) else self.vessels[vessel]

    def target_arclength(self, vessel: str | Vessel) -> float:
        """Arc length (m, from the neck) of the vessel's target centre along its centreline."""
        v = self._vessel(vessel)
        s, _ = project_onto_polyline(self.target_centres[v.name][None], v.centreline)
        return float(s[0])

    def target_region(self, vessel: str | Vessel, half_length: float = TARGET_HALF_LENGTH_M) -> np.ndarray:
        """(K, 3) centreline points within ``half_length`` (m) of the target centre, along the vessel."""
        v = self._vessel(vessel)
        s = arc_lengths(v.centreline)
        return v.centreline[np.abs(s - self.target_arclength(v)) <= half_length + 1e-12]

    def in_target_region(self, vessel: str | Vessel, points_P: np.ndarray,
                         half_length: float = TARGET_HALF_LENGTH_M) -> np.ndarray:
        """(N,) bool: points (N, 3) in P whose nearest centreline position is within ``half_length``
        of the target centre, measured along the vessel (not a 3D ball). Meant for points already known
        to lie on the vessel (render class 5/6)."""
        v = self._vessel(vessel)
        s, _ = project_onto_polyline(points_P, v.centreline)
        return np.abs(s - self.target_arclength(v)) <= half_length

    def meshes_flat(self) -> list[tuple[str, TriMesh]]:
        """(mesh key, mesh) pairs in a fixed order."""
        return [(key, m) for key in MESH_KEYS for m in self.meshes.get(key, [])]


# ---------------------------------------------------------------------------------------------
# Writing and loading.


def _r(x) -> list:
    """Nested lists of floats rounded to DECIMALS (stable JSON text)."""
    return (np.round(np.asarray(x, float), DECIMALS) + 0.0).tolist()


def phantom_json(phantom: Phantom) -> dict:
    """The phantom.json content for a phantom whose meshes are written as ``<name>.obj``."""
    doc = {"format": FORMAT,
           "meshes": {key: [f"{m.name}.obj" for m in phantom.meshes.get(key, [])]
                      for key in MESH_KEYS if phantom.meshes.get(key)},
           "vessels": {name: {"centreline": _r(v.centreline), "radius": round(v.radius, DECIMALS)}
                       for name, v in phantom.vessels.items()},
           "target_centres": {name: _r(c) for name, c in phantom.target_centres.items()},
           "seed": phantom.seed, "kind": phantom.kind, "generator_version": phantom.generator_version}
    if phantom.clips:
        doc["clips"] = [{"vessel": c.vessel, "fraction": round(float(c.fraction), DECIMALS),
                         "mesh": c.mesh, "X_PClip": _r(c.X_PClip)} for c in phantom.clips]
    if phantom.bench:
        doc["bench"] = {k: list(v) for k, v in phantom.bench.items()}
    if phantom.info:
        doc["info"] = phantom.info
    return doc


def write_phantom(phantom: Phantom, directory: Path) -> Path:
    """Write ``phantom.json`` and one OBJ (with normals) per mesh into ``directory``.

    Mesh names must be unique; the output is byte-identical for identical phantoms.
    Returns:
        the path of phantom.json.
    """
    directory = Path(directory)
    names = [m.name for _, m in phantom.meshes_flat()]
    if len(set(names)) != len(names):
        raise PhantomError(f"{directory}: mesh names are not unique: {sorted(names)}")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        for _, m in phantom.meshes_flat():
            write_obj(m, directory / f"{m.name}.obj")
        path = directory / JSON_NAME
        path.write_text(json.dumps(phantom_json(phantom), indent=1) + "\n")
    except OSError as e:
        raise PhantomError(f"{directory}: cannot write phantom ({e.strerror or e})") from None
    phantom.source_dir = directory
    return path


def _fail(path: Path, msg: str):
    raise PhantomError(f"{path}: {msg}")


def load_phantom(directory: Path) -> Phantom:
    """Read and validate a phantom directory (docs/architecture.md "User phantoms").

    Checks: phantom.json exists and parses, format tag, known mesh keys, every mesh file exists, reads
    and is non-empty and non-degenerate, each vessel has a mesh, a centreline of >= 2 points and >= 60 mm,
    a plausible radius, and a centreline inside its vessel meshes' bounding box (+ radius + 1 mm).
    Raises:
        PhantomError: one line naming the offending file.
    """
    directory = Path(directory)
    jpath = directory / JSON_NAME
    if not directory.is_dir():
        _fail(directory, "phantom directory not found")
    if not jpath.is_file():
        _fail(jpath, "not found (a phantom directory needs phantom.json)")
    try:
        doc = json.loads(jpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        _fail(jpath, f"cannot parse JSON ({e})")
    if not isinstance(doc, dict):
        _fail(jpath, "top level must be a JSON object")
    if doc.get("format") != FORMAT:
        _fail(jpath, f"format must be {FORMAT!r}, got {doc.get('format')!r}")
    mesh_doc = doc.get("meshes")
    if not isinstance(mesh_doc, dict) or not mesh_doc:
        _fail(jpath, "'meshes' must map mesh keys to lists of files")
    meshes: dict[str, list[TriMesh]] = {}
    stems: set[str] = set()
    for key, files in mesh_doc.items():
        if key not in MESH_KEYS:
            _fail(jpath, f"unknown mesh key {key!r} (expected one of {', '.join(MESH_KEYS)})")
        if isinstance(files, str):
            files = [files]
        if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
            _fail(jpath, f"meshes.{key} must be a list of file names")
        meshes[key] = []
        for fname in files:
            mpath = directory / fname
            try:
                mesh = read_mesh(mpath)
                check_mesh(mesh, str(mpath))
            except MeshError as e:
                raise PhantomError(str(e)) from None
            name, k = mesh.name, 1
            while name in stems:  # e.g. a/fat.obj and b/fat.obj: keep names unique for writing
                name, k = f"{mesh.name}_{k}", k + 1
            stems.add(name)
            mesh.name = name
            meshes[key].append(mesh)
    vessels_doc = doc.get("vessels")
    if not isinstance(vessels_doc, dict):
        _fail(jpath, "'vessels' must map cystic_duct/cystic_artery to {centreline, radius}")
    vessels: dict[str, Vessel] = {}
    for name in VESSELS:
        if name not in vessels_doc:
            _fail(jpath, f"vessels.{name} is missing")
        vd = vessels_doc[name]
        try:
            c = np.asarray(vd["centreline"], float)
            radius = float(vd["radius"])
        except (KeyError, TypeError, ValueError):
            _fail(jpath, f"vessels.{name} needs 'centreline' [[x, y, z], ...] and 'radius' (m)")
        if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2 or not np.all(np.isfinite(c)):
            _fail(jpath, f"vessels.{name}.centreline must be >= 2 finite [x, y, z] points")
        if not RADIUS_RANGE[0] <= radius <= RADIUS_RANGE[1]:
            _fail(jpath, f"vessels.{name}.radius {radius} m is outside {RADIUS_RANGE} m "
                         "(metres expected)")
        vessel = Vessel(name, c, radius)
        if vessel.length < MIN_CENTRELINE_LENGTH - 1e-9:
            _fail(jpath, f"vessels.{name}.centreline is {vessel.length * 1e3:.1f} mm long; a target "
                         f"region needs >= {MIN_CENTRELINE_LENGTH * 1e3:.0f} mm")
        if not meshes.get(name):
            _fail(jpath, f"vessel {name} has a centreline but no mesh (meshes.{name})")
        lo = np.min([m.vertices.min(axis=0) for m in meshes[name]], axis=0)
        hi = np.max([m.vertices.max(axis=0) for m in meshes[name]], axis=0)
        tol = CENTRELINE_TOLERANCE
        outside = np.any((c < lo - tol) | (c > hi + tol), axis=1)
        if outside.any():
            files = ", ".join(mesh_doc[name] if isinstance(mesh_doc[name], list) else [mesh_doc[name]])
            _fail(directory / files.split(", ")[0],
                  f"{int(outside.sum())} of {len(c)} centreline points of {name} lie outside this "
                  f"mesh's bounding box (first at {np.round(c[np.argmax(outside)], 4).tolist()} m); "
                  "do the centreline and mesh share frame P and metres?")
        vessels[name] = vessel
    centres = {}
    tc_doc = doc.get("target_centres") or {}
    if not isinstance(tc_doc, dict):
        _fail(jpath, "'target_centres' must map vessel names to [x, y, z]")
    for name, val in tc_doc.items():
        if name not in vessels:
            _fail(jpath, f"target_centres.{name}: unknown vessel")
        p = np.asarray(val, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            _fail(jpath, f"target_centres.{name} must be [x, y, z]")
        _, dist = project_onto_polyline(p[None], vessels[name].centreline)
        if dist[0] > vessels[name].radius + CENTRELINE_TOLERANCE:
            _fail(jpath, f"target_centres.{name} is {dist[0] * 1e3:.1f} mm from its centreline")
        centres[name] = p
    other_names = {m.name for m in meshes.get("other", [])}
    clips = []
    for i, cd in enumerate(doc.get("clips") or []):
        try:
            clip = PlacedClip(str(cd["vessel"]), float(cd["fraction"]),
                              np.asarray(cd["X_PClip"], float).reshape(4, 4), str(cd["mesh"]))
        except (KeyError, TypeError, ValueError):
            _fail(jpath, f"clips[{i}] needs vessel, fraction, mesh and a 4x4 X_PClip")
        if Path(clip.mesh).stem not in other_names:
            _fail(jpath, f"clips[{i}].mesh {clip.mesh!r} is not among meshes.other")
        clips.append(clip)
    bench = doc.get("bench") or {}
    if not isinstance(bench, dict):
        _fail(jpath, "'bench' must map ring/grasper to lists of mesh files")
    seed = doc.get("seed")
    return Phantom(meshes=meshes, vessels=vessels, target_centres=centres,
                   seed=int(seed) if isinstance(seed, int) else None,
                   kind=str(doc.get("kind") or "user"),
                   generator_version=str(doc.get("generator_version") or ""),
                   clips=clips, bench={k: list(v) for k, v in bench.items()}, source_dir=directory,
                   info=doc.get("info") or {})
