"""Assemble one phantom grammar draw: organs, vessel tree, fat and items, checked, as a Phantom in P.

Order of a draw (every random choice from ``default_rng([seed, GRAMMAR_STREAM, attempt])``): the neck's
height, the gallbladder (organs.gallbladder), the vessel tree (vessels.draw_tree), the liver mode and
liver, fat, supports, ring, grasper, retractor, clips. A draw that fails a check is redrawn with the next
attempt: a tube too short, too long, kinked, on the table or touching the other; a tube (beyond its first
15 mm) inside the gallbladder or the liver; a target region hidden from straight above by the gallbladder,
fat or an item (fat that would hide one is left out instead). Whether the cameras see the target regions
is the sample's business (the generator redraws the camera).
"""

from __future__ import annotations

import numpy as np

from lapclip.models.phantom.grammar.items import SUPPORTS, clips, grasper, retractor, ring, supports
from lapclip.models.phantom.grammar.organs import LIVER_MODES, fat_cluster, gallbladder, liver
from lapclip.models.phantom.grammar.vessels import Reject, draw_tree
from lapclip.models.phantom.mesh import DECIMALS, TriMesh, check_meshes, hidden_from, points_inside, tube
from lapclip.models.phantom.parts import visibility_origins
from lapclip.models.phantom.phantom import Phantom, PhantomError, PlacedClip, Vessel
from lapclip.systems.geometry import arc_length_middle, arc_lengths

GENERATOR_VERSION = "lapclip-phantom-grammar/1"
GRAMMAR_STREAM = 0x6A7A
MAX_ATTEMPTS = 60
# Probability that a draw shows no item at all (no support, ring, grasper, retractor or clip).
BARE_PROB = 0.15
# Probability of the swapped identity convention (vessels.draw_tree).
SWAP_PROB = 0.25


def _surface_samples(v: Vessel, skip: float) -> np.ndarray:
    """Points on a tube's surface (4 around, every 2 mm) beyond ``skip`` m from its start."""
    c = v.centreline[arc_lengths(v.centreline) > skip]
    out = [c + v.radius * 1.05 * np.asarray(d) for d in ((0, 0, -1), (0, 0, 1), (0, 1, 0), (0, -1, 0))]
    return np.concatenate(out)


def _cross_radius(mesh: TriMesh, q: np.ndarray, axis: np.ndarray) -> float:
    """Median distance from the axis through ``q`` of the mesh's vertices within 4 mm of q along it, m."""
    rel = mesh.vertices - q
    along = rel @ axis
    near = np.abs(along) < 0.004
    if near.sum() < 3:
        return 0.01
    return float(np.median(np.linalg.norm(rel[near] - np.outer(along[near], axis), axis=1)))


def _attempt(seed: int, attempt: int) -> Phantom:
    rng = np.random.default_rng([int(seed), GRAMMAR_STREAM, attempt])
    neck = np.array([0.0, 0.0, rng.uniform(0.03, 0.08)])
    gb = gallbladder(rng, neck)
    tree = draw_tree(rng, gb.neck, gb.body_start, gb.lead, np.array([1.0, 0.0, 0.0]), SWAP_PROB)
    vessels = {n: Vessel(n, np.round(c, DECIMALS), np.round(tree.radii[n], DECIMALS))
               for n, c in tree.centrelines.items()}
    for n, v in vessels.items():
        if gb.field.inside(_surface_samples(v, 0.015)).any():
            raise Reject(f"{n} runs through the gallbladder")
    gb.build_mesh()
    for n, v in vessels.items():
        if points_inside(_surface_samples(v, 0.015), gb.mesh).any():
            raise Reject(f"{n} runs through the gallbladder's surface")
    mode = LIVER_MODES[int(rng.choice(len(LIVER_MODES), p=[0.3, 0.25, 0.2, 0.15, 0.1]))]
    liver_mesh = liver(rng, gb, mode)
    if liver_mesh is not None:
        for n, v in vessels.items():
            if points_inside(_surface_samples(v, 0.015), liver_mesh).any():
                raise Reject(f"{n} runs inside the liver")
    targets = {n: np.round(arc_length_middle(v.centreline), DECIMALS) for n, v in vessels.items()}
    origins = {n: visibility_origins(v, targets[n]) for n, v in vessels.items()}
    occluders: list[TriMesh] = [gb.mesh]
    for n, o in origins.items():
        if hidden_from(o, occluders, None):
            raise Reject(f"{n} target region hidden by the gallbladder")
    fat = []
    for i in range(int(rng.integers(0, 6))):
        where = ("neck", "end", "under", "liver")[int(rng.integers(4))]
        for _ in range(4):
            blob = fat_cluster(rng, where, tree.centrelines, tree.radii, gb, liver_mesh, f"fat_{i}")
            if not any(hidden_from(o, [blob], None) for o in origins.values()):
                fat.append(blob)
                break
    other = [tube(line, r, 14, name) for name, line, r in tree.extras]
    bench: dict[str, list[str]] = {}
    bare = rng.uniform() < BARE_PROB
    kinds = {"supports": SUPPORTS[int(rng.integers(len(SUPPORTS)))]}
    for item, p in (("ring", 0.4), ("grasper", 0.5), ("retractor", 0.3)):
        kinds[item] = bool(rng.uniform() < p)
    n_clips = int(rng.integers(0, 6)) if rng.uniform() < 0.5 else 0
    placed = []
    if not bare:
        other += supports(rng, kinds["supports"], vessels)
        if kinds["ring"]:
            other.append(ring(rng, np.zeros(3)))
            bench["ring"] = ["ring.obj"]
        if kinds["grasper"]:
            q = gb.neck + gb.axis * rng.uniform(0.015, 0.03)
            other.append(grasper(rng, q, gb.axis, _cross_radius(gb.mesh, q, gb.axis)))
            bench["grasper"] = ["grasper.obj"]
        if kinds["retractor"]:
            tgt = (liver_mesh if liver_mesh is not None and rng.uniform() < 0.6 else gb.mesh).vertices
            edge = tgt[int(np.argmin(tgt @ np.array([rng.normal(), rng.normal(), 0.0])))]
            other.append(retractor(rng, edge - [0.0, 0.0, 0.004]))
        trocar = np.array([rng.uniform(0.0, 0.12), rng.uniform(-0.1, 0.1), rng.uniform(0.15, 0.3)])
        placed = clips(rng, vessels, n_clips, trocar)
    else:
        kinds = {"supports": "none", "ring": False, "grasper": False, "retractor": False}
    occluders = [gb.mesh] + fat + [m for m in other if not m.name.startswith(("ring",))]
    for n, o in origins.items():
        if hidden_from(o, occluders, None):
            raise Reject(f"{n} target region hidden")
    other += [m for m, *_ in placed]
    placed_clips = [PlacedClip(v, f, X, f"{m.name}.obj") for m, v, f, X in placed]
    meshes = {"liver": [liver_mesh] if liver_mesh is not None else [], "gallbladder": [gb.mesh], "fat": fat,
              "cystic_duct": [tube(vessels["cystic_duct"].centreline, vessels["cystic_duct"].radius, 16, "duct")],
              "cystic_artery": [tube(vessels["cystic_artery"].centreline, vessels["cystic_artery"].radius, 16,
                                     "artery")],
              "other": other}
    meshes = check_meshes(meshes, Reject)
    structure = dict(tree.structure)
    structure.update({"gallbladder_side": gb.side, "liver": mode, "fat": len(fat), "bare": bool(bare),
                      "items": {**kinds, "clips": len(placed_clips)}, "neck_height_mm": round(1e3 * float(neck[2]), 1)})
    return Phantom(meshes=meshes, vessels=vessels, target_centres=targets, seed=int(seed), kind="phantom",
                   generator_version=GENERATOR_VERSION, clips=placed_clips, bench=bench,
                   info={"family": "grammar", "attempts": attempt + 1, "structure": structure})


def build_grammar_phantom(seed: int) -> Phantom:
    """One draw of the phantom grammar (deterministic per seed).

    Raises:
        PhantomError: a bad seed, or no valid draw in MAX_ATTEMPTS attempts.
    """
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise PhantomError(f"seed must be a non-negative integer, got {seed!r}")
    last = ""
    for attempt in range(MAX_ATTEMPTS):
        try:
            return _attempt(int(seed), attempt)
        except (Reject, ValueError) as e:
            last = str(e)
    raise PhantomError(f"no valid grammar phantom for seed {seed} in {MAX_ATTEMPTS} attempts (last: {last})")
