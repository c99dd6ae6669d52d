"""``lapclip generate``: synthetic and phantom point-cloud datasets.

Each sample is rendered by Drake (RgbdSensor, headless VTK), labelled from the render labels (target
classes by arc length along the centreline), degraded by the Zivid-like noise model and preprocessed
exactly as the live PointCloudSource does (crop, outlier removal, table removal, 3 mm voxels), then
written in the sample format of :mod:`lapclip.systems.pointcloud.samples`.

Determinism: sample ``i`` of a dataset with seed ``S`` draws everything (phantom seed, camera pose,
noise) from ``numpy.random.default_rng(SeedSequence([S, i]))``, so it does not depend on shards,
workers or order, and the same seed gives byte-identical files. Runs are resumable (existing samples
are skipped; files appear atomically) and shardable (``--shard i/n`` takes indices i, i+n, ...).

Kinds:

* ``synthetic`` (generator version 3: the wide recipe; version 4 adds support rods and a
  junction tube): a new procedural phantom of the
  wide recipe per sample (``lapclip.models.phantom.builder.synthetic_wide_config``: either vessel on
  either side, parallel or diverging, gaps from 0.5 mm, tilted courses, diameters U[2, 6] mm, varied
  gallbladder/liver sizes, grasper, RCM ring, placed clips, support rods and a common-bile-duct-like
  junction tube as occluders), the whole phantom turned
  about the table normal by U[-180, 180] deg (vessel courses in any direction) and tilted by up to
  U[-10, 10] deg about x and y. Half the views use the paper's synthetic camera (incline U[30, 70] deg,
  distance U[0.30, 0.40] m, any azimuth, look-at jitter U[-5, 5] mm, rendered at a quarter of the Zivid
  resolution: 480 x 300, whose 0.4-0.6 mm pixels match the bench camera's sampling), the other half a
  bench-like view (incline U[25, 55] deg, distance U[0.9, 1.6] m, any azimuth, half resolution 960 x 600),
  all with the Zivid-like noise. Version 2's narrow synthetic set (the phantom recipe with 2-4 mm
  vessels, close views only) is ``--recipe narrow``.
* ``phantom``: 12 distinct procedural phantoms (``--phantoms N``: N) (``--family procedural``, the default;
  ``--family rodlet``
  builds them with the independent rodlet recipe of lapclip.models.phantom.rodlet, the transfer test
  family that no training set uses; ``--family wide`` with the procedural builder and the wide recipe's
  anatomy, ``builder.phantom_wide_config``) of kind "phantom" (5 mm vessels, RCM ring, grasper,
  0-5 placed clips; phantom seed ``S * 1000 + i % N``) or the user phantom of ``--phantom DIR``, with
  a small pose jitter of the phantom on the table (+-5 mm, +-3 deg yaw), seen by the fixed bench camera
  with +-5 mm / +-0.5 deg jitter, rendered at half the Zivid resolution (960 x 600: ~1 mm pixels at
  1.3 m, still 3x finer than the voxels).

If a sample shows no target point of a vessel (occluded), the camera pose is drawn again (up to 4
times, from the same per-sample generator).

This module holds the sample generator and the dataset run (resume, shards, workers, manifest); the
cameras, the random camera and scene poses, the families and recipes are in views.py.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from lapclip.diagrams.experiments.families import (
    FREE_VIEW_FAMILIES,
    OWN_FAMILIES,
    best_of_views,
    build_family_phantom,
    grammar_sample,
)
from lapclip.diagrams.experiments.views import (
    X_WP_BENCH,
    add_table,
    bench_camera_pose,
    bench_like_camera_pose,
    check_family_recipe,
    phantom_camera,
    sample_rng,
    synthetic_camera,
    synthetic_camera_pose,
    synthetic_scene_pose,
)
from lapclip.systems.geometry import TARGET_HALF_LENGTH_M
from lapclip.systems.pointcloud.camera import CloudRenderer, depth_to_points, label_targets
from lapclip.systems.pointcloud.config import PreprocessConfig
from lapclip.systems.pointcloud.noise import apply_depth_noise
from lapclip.systems.pointcloud.preprocess import preprocess
from lapclip.systems.pointcloud.samples import (
    GENERATOR_VERSION,
    SampleError,
    class_counts,
    load_sample,
    make_sample,
    sample_name,
    write_manifest,
    write_sample,
)
from lapclip.systems.types import (
    CLASS_NAMES,
    NUM_CLASSES,
    VESSELS,
)

log = logging.getLogger(__name__)

# Allowance on "within radius of the centreline" for tessellation and depth noise, m.
TARGET_TOLERANCE = 0.0015
# Distinct phantoms of a phantom-kind dataset.
PHANTOMS_PER_DATASET = 12
CAMERA_RETRIES = 4
SCENES = ("procedural", "test")


class SampleGenerator:
    """Makes samples of one kind in one process (keeps the renderers and a phantom cache).

    Args:
        kind: "synthetic" or "phantom".
        phantom_dir: a user phantom directory (phantom kind only) instead of procedural phantoms.
        scene: "procedural" (lapclip.models.phantom) or "test" (the primitive stand-in scene of
            lapclip.systems.pointcloud.testscene, for tests).
        preprocess_config: PreprocessConfig (default: the reference values).
    """

    def __init__(self, kind: str, phantom_dir: Path | None = None, scene: str = "procedural",
                 preprocess_config: PreprocessConfig | None = None, family: str = "procedural",
                 recipe: str = "wide", phantoms: int = PHANTOMS_PER_DATASET):
        check_family_recipe(kind, family, recipe)
        if phantoms < 1:
            raise ValueError(f"--phantoms must be >= 1, got {phantoms}")
        self.phantoms = int(phantoms)
        if kind not in ("synthetic", "phantom"):
            raise ValueError(f"kind must be 'synthetic' or 'phantom', got {kind!r}")
        if scene not in SCENES:
            raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
        if phantom_dir is not None and kind != "phantom":
            raise ValueError("--phantom DIR is for --kind phantom only")
        self.kind = kind
        self.scene = scene
        self.family = family
        self.recipe = recipe
        self.wide = kind == "synthetic" and recipe == "wide" and scene == "procedural"
        self._far_renderer = None
        self.phantom_dir = None if phantom_dir is None else Path(phantom_dir)
        self.camera = synthetic_camera() if kind == "synthetic" else phantom_camera()
        self.preprocess_config = preprocess_config or PreprocessConfig()
        self.renderer = CloudRenderer(self.camera)
        self._user_phantom = None
        self._scene_key = None
        self._scene_renderer = None
        if self.phantom_dir is not None:
            from lapclip.models.phantom.phantom import load_phantom
            self._user_phantom = load_phantom(self.phantom_dir)

    # -- scene ---------------------------------------------------------------------------------

    def _phantom(self, phantom_seed: int):
        if self._user_phantom is not None:
            return self._user_phantom
        if self.scene == "test":
            from lapclip.systems.pointcloud.testscene import make_test_scene
            return make_test_scene(phantom_seed, radius=0.0025 if self.kind == "phantom" else None)
        if self.family in OWN_FAMILIES:   # rodlet, tray, catenary, grammar (families.py)
            return build_family_phantom(self.family, phantom_seed)
        from lapclip.models.phantom.builder import build_phantom, phantom_wide_config, synthetic_wide_config
        if self.family == "wide":
            return build_phantom(phantom_seed, self.kind, config=phantom_wide_config())
        return build_phantom(phantom_seed, self.kind, config=synthetic_wide_config() if self.wide else None)

    def _set_scene(self, phantom, X_WP: RigidTransform, key, renderer=None):
        renderer = renderer or self.renderer
        if key == self._scene_key and renderer is self._scene_renderer:
            return
        if self.scene == "test" and self._user_phantom is None:
            from lapclip.systems.pointcloud.testscene import add_test_scene

            def add(sg):
                add_table(sg)
                add_test_scene(sg, phantom, X_WP, table=False)
        else:
            from lapclip.models.phantom.scene import AddPhantomGeometry

            def add(sg):
                add_table(sg)
                AddPhantomGeometry(sg, phantom, X_WP, proximity=False)
        renderer.set_scene(add)
        self._scene_key = key
        self._scene_renderer = renderer

    # -- one sample ----------------------------------------------------------------------------

    def make(self, seed: int, index: int) -> dict:
        """The sample ``index`` of the dataset with seed ``seed`` (a dict in the sample format)."""
        if self.family in FREE_VIEW_FAMILIES and self.scene == "procedural":  # drawn cameras (families.py)
            return grammar_sample(self, seed, index)
        rng = sample_rng(seed, index)
        sample_seed = int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])
        if self._user_phantom is not None:
            phantom_seed = -1 if self._user_phantom.seed is None else int(self._user_phantom.seed)
        elif self.kind == "synthetic":
            phantom_seed = int(rng.integers(0, 2**31 - 1))
        else:
            phantom_seed = int(seed) * 1000 + int(index) % self.phantoms
        phantom = self._phantom(phantom_seed)
        if self.kind == "phantom":
            yaw = np.radians(rng.uniform(-3.0, 3.0))
            X_WP = RigidTransform(RotationMatrix.MakeZRotation(yaw),
                                  X_WP_BENCH.translation() + np.r_[rng.uniform(-0.005, 0.005, 2), 0.0])
        elif self.wide:
            X_WP = synthetic_scene_pose(rng)
        else:
            X_WP = X_WP_BENCH
        # Wide synthetic: the view kind (close, paper ranges | far, bench-like) is drawn per sample.
        far = self.wide and rng.uniform() < 0.5
        renderer = self.renderer
        if far:
            if self._far_renderer is None:
                self._far_renderer = CloudRenderer(phantom_camera())
            renderer = self._far_renderer
        self._set_scene(phantom, X_WP, (phantom_seed, tuple(np.round(X_WP.GetAsMatrix4().ravel(), 12))),
                        renderer)
        centres_W = {v: X_WP @ np.asarray(phantom.target_centres[v], float) for v in VESSELS}
        p_Wcentre = 0.5 * (centres_W[VESSELS[0]] + centres_W[VESSELS[1]])

        def one_view():
            if far:
                X_WC = bench_like_camera_pose(rng, p_Wcentre)
            elif self.kind == "synthetic":
                X_WC = synthetic_camera_pose(rng, p_Wcentre)
            else:
                X_WC = bench_camera_pose(rng, self.camera)
            return self._capture(rng, phantom, X_WP, X_WC, seed=sample_seed, phantom_seed=phantom_seed,
                                 renderer=renderer)

        return best_of_views(CAMERA_RETRIES, one_view)

    def _capture(self, rng, phantom, X_WP, X_WC, seed, phantom_seed, renderer=None) -> dict:
        renderer = renderer or self.renderer
        depth, classes = renderer.render(X_WC)
        depth = apply_depth_noise(depth, renderer.K, self.camera.noise, rng)
        points_C, valid = depth_to_points(depth, renderer.K)
        labels = classes[valid]
        X_CP = X_WC.inverse() @ X_WP
        R, p = X_CP.rotation().matrix(), X_CP.translation()
        lines = {v: phantom.vessels[v].centreline @ R.T + p for v in VESSELS}
        centres = {v: R @ np.asarray(phantom.target_centres[v], float) + p for v in VESSELS}
        radii = {v: float(phantom.vessels[v].radius) for v in VESSELS}
        labels = label_targets(points_C, labels, lines, centres, TARGET_HALF_LENGTH_M, radii,
                               TARGET_TOLERANCE)
        pts, lab = preprocess(points_C, labels, X_WC, self.preprocess_config)
        return make_sample(pts, lab, X_WC, renderer.intrinsics, self.kind, seed, phantom_seed,
                           lines, centres, radii)


# -- the dataset run ---------------------------------------------------------------------------

_WORKER: SampleGenerator | None = None


def _init_worker(kind, phantom_dir, scene, single_thread, family="procedural", recipe="wide",
                 phantoms=PHANTOMS_PER_DATASET):
    global _WORKER
    if single_thread:
        os.environ["OMP_NUM_THREADS"] = "1"
    _WORKER = SampleGenerator(kind, phantom_dir, scene, family=family, recipe=recipe, phantoms=phantoms)


def _make_one(job):
    seed, index, path = job
    d = _WORKER.make(seed, index)
    write_sample(path, d)
    return index, class_counts(d["labels"]), len(d["points"]), int(d["phantom_seed"])


def parse_shard(text: str) -> tuple[int, int]:
    """'i/n' -> (i, n) with 0 <= i < n."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like i/n (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard i/n needs 0 <= i < n, got {text!r}")
    return i, n


def dataset_identity(kind: str, seed: int, phantom_dir, scene: str, family: str, recipe: str,
                     phantoms: int = PHANTOMS_PER_DATASET) -> dict:
    """The fields that say which dataset a folder holds; a folder never mixes two identities. (The
    count is not one of them: sample i depends on (seed, i) only, so a dataset may grow.)"""
    return {"generator_version": GENERATOR_VERSION, "kind": kind, "seed": int(seed),
            "phantom_dir": None if phantom_dir is None else str(Path(phantom_dir).resolve()),
            "scene": scene, "family": family if kind == "phantom" else None,
            "recipe": recipe if kind == "synthetic" else None,
            # (only where it differs from the default, so that older folders keep their identity)
            **({"phantoms": int(phantoms)} if kind == "phantom" and phantom_dir is None
               and phantoms != PHANTOMS_PER_DATASET else {})}


def check_samples_match_manifest(folder: Path | str) -> None:
    """Refuse a folder whose samples are not the dataset its manifest names: each generated sample i
    carries its kind, its seed (from the dataset seed and i) and, for the phantom kind, its phantom seed
    (``SEED * 1000 + i % N``); a sample copied in from another seed or kind differs. Reads only those
    fields. Raises ValueError naming the first sample that differs."""
    import json

    from lapclip.systems.pointcloud.samples import sample_index, sample_paths

    folder = Path(folder)
    manifest = folder / "manifest.json"
    if not manifest.is_file():
        return
    try:
        m = json.loads(manifest.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{manifest}: unreadable manifest ({e})") from None
    kind, seed = m.get("kind"), m.get("seed")
    if kind not in ("synthetic", "phantom") or not isinstance(seed, int):
        return   # (imported real data: no seeds to check)
    phantoms = int(m.get("phantoms", PHANTOMS_PER_DATASET))
    for path in sample_paths(folder):
        i = sample_index(path)
        with np.load(path) as d:
            got_kind, got_seed, got_phantom = str(d["kind"]), int(d["seed"]), int(d["phantom_seed"])
        want_seed = int(np.random.SeedSequence([int(seed), int(i)]).generate_state(1)[0])
        if got_kind != kind:
            raise ValueError(f"{path}: a {got_kind} sample in a {kind} dataset ({manifest}); evaluate one dataset "
                             "per folder")
        if got_seed != want_seed:
            raise ValueError(f"{path}: not sample {i} of seed {seed} ({manifest}): it comes from another dataset")
        if kind == "phantom" and m.get("phantom_dir") is None and got_phantom != seed * 1000 + i % phantoms:
            raise ValueError(f"{path}: phantom seed {got_phantom}, but sample {i} of seed {seed} uses "
                             f"{seed * 1000 + i % phantoms} ({manifest}): it comes from another dataset")


def check_same_dataset(out: Path, identity: dict) -> None:
    """Refuse to add samples to a folder that holds another dataset (kind, seed, version, family ...).

    Raises:
        SampleError: the folder holds samples but no manifest (origin unknown), or a manifest whose
            identity differs (the message names the first differing field).
    """
    manifests = sorted(out.glob("manifest*.json"))
    if not manifests:
        if any(out.glob("sample_*.npz")):
            raise SampleError(f"{out}: holds samples but no manifest.json (not made by lapclip generate); "
                              "choose an empty folder")
        return
    import json
    for m in manifests:
        try:
            have = json.loads(m.read_text())
        except (OSError, ValueError) as e:
            raise SampleError(f"{m}: unreadable manifest ({e}); choose an empty folder") from None
        for key, want in identity.items():
            got = have.get(key, "(missing)")
            if key == "phantom_dir" and got not in (None, "(missing)"):
                got = str(Path(got).resolve())
            if key in ("family", "recipe") and got == "(missing)":
                continue
            if got != want:
                raise SampleError(f"{out}: holds another dataset ({key} {got!r}, this run {want!r}); "
                                  "choose an empty folder or the same settings")


def generate(kind: str, count: int, seed: int, out: Path | str, shard: tuple[int, int] = (0, 1),
             workers: int = 1, phantom_dir: Path | str | None = None, progress: bool = True,
             scene: str = "procedural", family: str = "procedural", recipe: str = "wide",
             phantoms: int = PHANTOMS_PER_DATASET) -> dict:
    """Generate samples ``0 .. count-1`` (this shard's share) into ``out``; returns the manifest.

    Args:
        kind: "synthetic" or "phantom". count: dataset size (all shards). seed: dataset seed.
        out: output folder (created). shard: (i, n): this run makes the indices i, i+n, i+2n, ...
        workers: processes (1: in this process). phantom_dir: user phantom (phantom kind).
        progress: show a tqdm bar. scene: "procedural" or "test" (see SampleGenerator).
        family: phantom kind's builder ("procedural" | "rodlet"). recipe: synthetic ("wide" | "narrow").
        phantoms: phantom kind: how many distinct phantoms the samples cycle through (default 12).
    Raises:
        SampleError: ``out`` holds another dataset (never mixed) or is not writable.
    """
    check_family_recipe(kind, family, recipe)
    if count < 1:
        raise ValueError(f"--count must be >= 1, got {count}")
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if phantoms < 1:
        raise ValueError(f"--phantoms must be >= 1, got {phantoms}")
    if kind not in ("synthetic", "phantom"):
        raise ValueError(f"kind must be 'synthetic' or 'phantom', got {kind!r}")
    if phantom_dir is not None:
        if kind != "phantom":
            raise ValueError("--phantom DIR is for --kind phantom only")
        from lapclip.models.phantom.phantom import load_phantom
        load_phantom(Path(phantom_dir))  # fail here, with the loader's one-line error, not in a worker
    i_shard, n_shard = shard
    out = Path(out)
    identity = dataset_identity(kind, seed, phantom_dir, scene, family, recipe, phantoms)
    if out.is_dir():
        check_same_dataset(out, identity)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise SampleError(f"{out}: output folder is not writable ({e.strerror or e})") from None
    name = "manifest.json" if n_shard == 1 else f"manifest_shard_{i_shard}of{n_shard}.json"
    if not (out / name).exists():  # the identity first, so that an interrupted run can be resumed
        write_manifest(out / name, {"format": "lapclip-samples/1", **identity, "count": int(count),
                                    "complete": False})
    indices = list(range(i_shard, count, n_shard))
    todo, skipped = [], []
    for i in indices:
        (skipped if (out / sample_name(i)).exists() else todo).append(i)
    counts = np.zeros(NUM_CLASSES, np.int64)
    n_points, phantom_seeds = [], set()
    for i in skipped:
        d = load_sample(out / sample_name(i))
        counts += class_counts(d["labels"])
        n_points.append(len(d["points"]))
        phantom_seeds.add(d["phantom_seed"])
    jobs = [(seed, i, out / sample_name(i)) for i in todo]
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(indices), initial=len(skipped), desc=f"generate {kind}", unit="cloud")

    def account(result):
        _, c, n, ps = result
        counts[:] += c
        n_points.append(n)
        phantom_seeds.add(ps)
        if bar is not None:
            bar.update(1)

    if workers == 1 or len(jobs) <= 1:
        _init_worker(kind, phantom_dir, scene, False, family, recipe, phantoms)
        for job in jobs:
            account(_make_one(job))
    else:
        with _pool(workers, kind, phantom_dir, scene, family, recipe, phantoms) as pool:
            for result in pool.imap_unordered(_make_one, jobs):
                account(result)
    if bar is not None:
        bar.close()
    elapsed = time.perf_counter() - t0
    total = counts.sum()
    manifest = {
        "format": "lapclip-samples/1",
        **identity,
        "count": int(count),
        "complete": True,
        "shard": [int(i_shard), int(n_shard)],
        "samples": len(indices),
        "samples_written": len(todo),
        "samples_skipped": len(skipped),
        "phantom_seeds": sorted(int(s) for s in phantom_seeds),
        "points_per_sample": {"min": int(min(n_points, default=0)), "max": int(max(n_points, default=0)),
                              "mean": float(np.mean(n_points)) if n_points else 0.0},
        "class_counts": {CLASS_NAMES[c]: int(counts[c]) for c in range(NUM_CLASSES)},
        "class_frequencies": {CLASS_NAMES[c]: (float(counts[c] / total) if total else 0.0)
                              for c in range(NUM_CLASSES)},
        "elapsed_s": round(elapsed, 3),
        "clouds_per_s": round(len(todo) / elapsed, 3) if todo and elapsed > 0 else None,
        "workers": int(workers),
    }
    write_manifest(out / name, manifest)
    return manifest


def _pool(workers: int, kind: str, phantom_dir, scene: str, family: str = "procedural",
          recipe: str = "wide", phantoms: int = PHANTOMS_PER_DATASET):
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["lapclip.systems.pointcloud.camera",
                                "lapclip.systems.pointcloud.preprocess",
                                "lapclip.models.phantom.scene"])
    return ctx.Pool(workers, initializer=_init_worker,
                    initargs=(kind, phantom_dir, scene, True, family, recipe, phantoms))


def bench_generate(n: int = 40, workers: int = 2, seed: int = 0, scene: str = "procedural") -> float:
    """Steady-state synthetic clouds per second with ``workers`` processes (``lapclip bench``:
    generate_clouds_per_s): each worker first makes one untimed sample (process start-up, VTK
    start-up), then ``n`` samples are timed, written to a temporary folder."""
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        warm = [(seed, n + i, Path(tmp) / sample_name(n + i)) for i in range(workers)]
        jobs = [(seed, i, Path(tmp) / sample_name(i)) for i in range(n)]
        if workers == 1:
            _init_worker("synthetic", None, scene, False)
            _make_one(warm[0])
            t0 = time.perf_counter()
            for job in jobs:
                _make_one(job)
            return n / (time.perf_counter() - t0)
        with _pool(workers, "synthetic", None, scene) as pool:
            pool.map(_make_one, warm, chunksize=1)
            t0 = time.perf_counter()
            for _ in pool.imap_unordered(_make_one, jobs):
                pass
            return n / (time.perf_counter() - t0)
