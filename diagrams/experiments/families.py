"""Phantom families of ``lapclip generate --kind phantom --family NAME`` and the grammar's free views.

Families, each its own recipe (models/phantom/README.md): ``procedural`` and ``wide`` (the procedural
builder), ``rodlet`` (lapclip.models.phantom.rodlet), ``tray`` (lapclip.models.phantom.tray),
``catenary`` (lapclip.models.phantom.catenary): bench phantoms seen by the bench camera; and ``grammar``
(lapclip.models.phantom.grammar): a new structure per phantom, seen by a drawn 3D camera from anywhere on
the hemisphere (:func:`grammar_sample`), the pre-training distribution of the leave-one-family-out protocol
(lofo.py).
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.diagrams.experiments.views import X_WP_BENCH, add_table, sample_rng
from lapclip.systems.geometry import TARGET_HALF_LENGTH_M
from lapclip.systems.pointcloud.camera import CloudRenderer, depth_to_points, label_targets
from lapclip.systems.pointcloud.noise import apply_depth_noise
from lapclip.systems.pointcloud.preprocess import preprocess
from lapclip.systems.pointcloud.samples import class_counts, make_sample
from lapclip.systems.types import VESSEL_TARGET_LABEL, VESSELS

# Families built by their own module (the procedural builder's two are built in generate.py).
OWN_FAMILIES = ("rodlet", "tray", "catenary", "grammar")
# Families whose samples are seen from a drawn camera anywhere on the hemisphere (not the bench camera).
FREE_VIEW_FAMILIES = ("grammar",)
# Camera draws per grammar sample until both target regions show.
GRAMMAR_CAMERA_RETRIES = 8
TARGET_TOLERANCE = 0.0015


def build_family_phantom(family: str, seed: int):
    """The phantom ``seed`` of one of OWN_FAMILIES."""
    if family == "rodlet":
        from lapclip.models.phantom.rodlet import build_rodlet_phantom
        return build_rodlet_phantom(seed)
    if family == "tray":
        from lapclip.models.phantom.tray import build_tray_phantom
        return build_tray_phantom(seed)
    if family == "catenary":
        from lapclip.models.phantom.catenary import build_catenary_phantom
        return build_catenary_phantom(seed)
    if family == "grammar":
        from lapclip.models.phantom.grammar import build_grammar_phantom
        return build_grammar_phantom(seed)
    raise ValueError(f"not a family with its own builder: {family!r}")


def grammar_scene_pose(rng: np.random.Generator) -> RigidTransform:
    """X_WP of a grammar scene: P turned about the table normal by U[-180, 180] deg, tilted by U[-8, 8] deg
    about x and y, shifted by U[-15, 15] mm on the table."""
    yaw = rng.uniform(-np.pi, np.pi)
    tilt = np.radians(rng.uniform(-8.0, 8.0, 2))
    R = RotationMatrix.MakeZRotation(yaw) @ RotationMatrix.MakeXRotation(tilt[0]) \
        @ RotationMatrix.MakeYRotation(tilt[1])
    return RigidTransform(R, X_WP_BENCH.translation() + np.r_[rng.uniform(-0.015, 0.015, 2), 0.0])


class _Renderers:
    """One CloudRenderer per sensor profile in this process, each remembering its scene."""

    def __init__(self):
        self.by_profile: dict[str, CloudRenderer] = {}
        self.scene: dict[str, tuple] = {}

    def get(self, view, phantom, X_WP, key) -> CloudRenderer:
        from lapclip.models.phantom.scene import AddPhantomGeometry

        r = self.by_profile.get(view.profile)
        if r is None:
            r = self.by_profile[view.profile] = CloudRenderer(view.camera)
        if self.scene.get(view.profile) != key:
            def add(sg):
                add_table(sg)
                AddPhantomGeometry(sg, phantom, X_WP, proximity=False)
            r.set_scene(add)
            self.scene[view.profile] = key
        return r


_RENDERERS = _Renderers()


def grammar_sample(gen, seed: int, index: int) -> dict:
    """Sample ``index`` of a grammar dataset of seed ``seed`` (the sample format of
    lapclip.systems.pointcloud.samples, kind "phantom", all 7 classes): phantom ``seed * 1000 + index %
    gen.phantoms``, the scene pose, then camera views (cameras.draw_view) until both target regions show
    (up to GRAMMAR_CAMERA_RETRIES; the view showing most is kept). ``gen``: the SampleGenerator (its
    ``_phantom`` cache, ``phantoms`` and ``preprocess_config``)."""
    from lapclip.models.phantom.grammar.cameras import draw_view

    rng = sample_rng(seed, index)
    sample_seed = int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])
    phantom_seed = int(seed) * 1000 + int(index) % gen.phantoms
    phantom = gen._phantom(phantom_seed)
    X_WP = grammar_scene_pose(rng)
    key = (phantom_seed, tuple(np.round(X_WP.GetAsMatrix4().ravel(), 12)))
    centres_W = {v: X_WP @ np.asarray(phantom.target_centres[v], float) for v in VESSELS}
    p_Wcentre = 0.5 * (centres_W[VESSELS[0]] + centres_W[VESSELS[1]])

    def one_view():
        view = draw_view(rng, p_Wcentre)
        renderer = _RENDERERS.get(view, phantom, X_WP, key)
        return capture(rng, renderer, view, phantom, X_WP, sample_seed, phantom_seed, gen.preprocess_config)

    return best_of_views(GRAMMAR_CAMERA_RETRIES, one_view)


def best_of_views(tries: int, capture_one) -> dict:
    """``capture_one()`` up to ``tries`` times: the first sample that shows both vessels' target regions,
    else the one that shows the most of them (the earliest among equals)."""
    best = None
    for _ in range(tries):
        sample = capture_one()
        counts = class_counts(sample["labels"])
        n_targets = sum(counts[VESSEL_TARGET_LABEL[v]] > 0 for v in VESSELS)
        if best is None or n_targets > best[0]:
            best = (n_targets, sample)
        if n_targets == len(VESSELS):
            break
    return best[1]


def capture(rng, renderer: CloudRenderer, view, phantom, X_WP: RigidTransform, seed: int, phantom_seed: int,
            preprocess_config) -> dict:
    """Render one view, add its camera's noise, label the target regions by arc length and preprocess as
    the live PointCloudSource does."""
    depth, classes = renderer.render(view.X_WC)
    depth = apply_depth_noise(depth, renderer.K, view.camera.noise, rng)
    points_C, valid = depth_to_points(depth, renderer.K)
    labels = classes[valid]
    X_CP = view.X_WC.inverse() @ X_WP
    R, p = X_CP.rotation().matrix(), X_CP.translation()
    lines = {v: phantom.vessels[v].centreline @ R.T + p for v in VESSELS}
    centres = {v: R @ np.asarray(phantom.target_centres[v], float) + p for v in VESSELS}
    radii = {v: float(phantom.vessels[v].radius) for v in VESSELS}
    labels = label_targets(points_C, labels, lines, centres, TARGET_HALF_LENGTH_M, radii, TARGET_TOLERANCE)
    pts, lab = preprocess(points_C, labels, view.X_WC, preprocess_config)
    return make_sample(pts, lab, view.X_WC, renderer.intrinsics, "phantom", seed, phantom_seed, lines, centres,
                       radii)
