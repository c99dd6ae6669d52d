"""A small stand-in scene built from Drake primitives, for tests and as a fallback phantom.

Liver (box, class 0), gallbladder (ellipsoid, class 3), fat (spheres, class 4), cystic duct and cystic
artery (chains of cylinders along curved centrelines, classes 5 and 6) and the table (box, top at
z = 0 of W, class 0). Geometry is in the phantom frame P (bench layout: origin on the table below the
gallbladder neck, +x along the vessels), placed in W by X_WP.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import Box, Cylinder, Ellipsoid, GeometryInstance, PerceptionProperties, RenderLabel, Rgba, Sphere
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.systems.geometry import arc_lengths
from lapclip.systems.types import (
    ARTERY_OTHER,
    BACKGROUND,
    CLASS_RENDER_LABEL_OFFSET,
    DUCT_OTHER,
    FAT,
    GALLBLADDER,
)


@dataclass
class StandInVessel:
    """centreline (M, 3) m in P; radius m."""

    centreline: np.ndarray
    radius: float


@dataclass
class StandInScene:
    """What :func:`add_test_scene` registered: vessels and target centres in P (like a Phantom)."""

    vessels: dict = field(default_factory=dict)
    target_centres: dict = field(default_factory=dict)


def _register(scene_graph, source_id, shape, X_WG, cls: int, name: str):
    gi = GeometryInstance(X_WG, shape, name)
    props = PerceptionProperties()
    props.AddProperty("label", "id", RenderLabel(CLASS_RENDER_LABEL_OFFSET + cls))
    props.AddProperty("phong", "diffuse", Rgba(0.8, 0.6, 0.6, 1.0))
    gi.set_perception_properties(props)
    scene_graph.RegisterAnchoredGeometry(source_id, gi)


def make_test_scene(seed: int = 0, radius: float | None = None) -> StandInScene:
    """Random vessel centrelines (in P) for the stand-in scene; radius U[1, 2] mm unless given."""
    rng = np.random.default_rng(seed)
    scene = StandInScene()
    for k, (name, y0) in enumerate((("cystic_duct", 0.012), ("cystic_artery", -0.015))):
        r = float(radius if radius is not None else rng.uniform(0.001, 0.002))
        x = np.linspace(0.0, 0.10, 41)
        bend = rng.uniform(-0.01, 0.01)
        y = y0 + bend * np.sin(np.pi * x / 0.10) + rng.uniform(-0.003, 0.003)
        z = 0.045 - 0.15 * x + rng.uniform(-0.003, 0.003)
        line = np.column_stack([x + 0.005, y, z])
        scene.vessels[name] = StandInVessel(line, r)
        s = arc_lengths(line)
        i = int(np.searchsorted(s, s[-1] / 2))
        scene.target_centres[name] = line[i].copy()
    return scene


def add_test_scene(scene_graph, scene: StandInScene, X_WP: RigidTransform, table: bool = True):
    """Register the stand-in scene's geometry as anchored geometry (labels offset + class)."""
    src = scene_graph.RegisterSource("lapclip_test_scene")

    def put(shape, X_PG, cls, name):
        _register(scene_graph, src, shape, X_WP @ X_PG, cls, name)

    if table:
        put(Box(0.8, 0.8, 0.02), RigidTransform([0.0, 0.0, -0.01]), BACKGROUND, "table")
    put(Ellipsoid(0.09, 0.08, 0.025), RigidTransform([0.06, 0.0, 0.0]), BACKGROUND, "liver")
    put(Ellipsoid(0.035, 0.025, 0.02), RigidTransform([-0.03, 0.0, 0.05]), GALLBLADDER, "gallbladder")
    put(Sphere(0.008), RigidTransform([0.03, 0.0, 0.035]), FAT, "fat_0")
    put(Sphere(0.006), RigidTransform([0.09, -0.004, 0.028]), FAT, "fat_1")
    for name, cls in (("cystic_duct", DUCT_OTHER), ("cystic_artery", ARTERY_OTHER)):
        v = scene.vessels[name]
        knots = v.centreline[::4] if (len(v.centreline) - 1) % 4 == 0 else v.centreline
        for j, (a, b) in enumerate(zip(knots[:-1], knots[1:])):
            d = b - a
            length = float(np.linalg.norm(d))
            z = d / length
            R = RotationMatrix.MakeFromOneVector(z, 2)
            put(Cylinder(v.radius, length + v.radius * 0.5), RigidTransform(R, (a + b) / 2), cls,
                f"{name}_{j}")
            put(Sphere(v.radius), RigidTransform(b), cls, f"{name}_joint_{j}")
    return scene
