"""The lapclip point-cloud sample format, its datasets and manifests.

One sample is one compressed NumPy archive ``sample_000123.npz`` (index zero-padded to 6 digits)
holding:

==========================  =============  ===================================================
key                         dtype / shape  meaning
==========================  =============  ===================================================
points                      float32 (N,3)  preprocessed points, m, camera frame C
labels                      uint8 (N,)     7-class ids (docs/architecture.md "Classes"); phantom
                                           samples keep all 7, real samples have 0/1/2 only
X_WC                        float64 (4,4)  camera pose in the world W (homogeneous matrix)
intrinsics                  float64 (6,)   [width, height, fx, fy, cx, cy] of the capture
centreline_<v>              float64 (M,3)  true centreline of vessel v in C, m ((0,3) if unknown)
target_centre_<v>           float64 (3,)   target-region centre of v in C, m (NaN if unknown)
radius_<v>                  float64 ()     vessel radius, m (NaN if unknown)
kind                        str            "synthetic" | "phantom" | "real"
generator_version           str            e.g. "lapclip-generate/2"
seed                        int64 ()       the sample's seed (dataset seed and index, see generate)
phantom_seed                int64 ()       seed of the phantom it shows (-1 if none)
==========================  =============  ===================================================

for each vessel v in ("cystic_duct", "cystic_artery"). Files are written byte-reproducibly (zip
entries with a fixed timestamp, in a fixed order) to a temporary file in the same folder and renamed
into place, so a sample either exists completely or not at all.

A dataset folder holds the samples and ``manifest.json`` (generator version, kind, seeds, counts,
class frequencies); a sharded run writes ``manifest_shard_<i>of<n>.json`` instead.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from lapclip.systems.types import NUM_CLASSES, VESSELS, to_three_labels

GENERATOR_VERSION = "lapclip-generate/4"
KINDS = ("synthetic", "phantom", "real")
SAMPLE_PREFIX = "sample_"
_FIXED_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


class SampleError(ValueError):
    """A sample file that cannot be read or a sample dict that does not follow the format."""


def sample_name(index: int) -> str:
    """File name of sample ``index``: ``sample_000123.npz``."""
    return f"{SAMPLE_PREFIX}{int(index):06d}.npz"


def sample_index(path: Path | str) -> int:
    """Index of a sample file name (inverse of :func:`sample_name`)."""
    stem = Path(path).name
    if not (stem.startswith(SAMPLE_PREFIX) and stem.endswith(".npz")):
        raise SampleError(f"{path}: not a sample file name (sample_NNNNNN.npz)")
    return int(stem[len(SAMPLE_PREFIX):-4])


def make_sample(points, labels, X_WC, intrinsics, kind: str, seed: int, phantom_seed: int = -1,
                centrelines_C: dict | None = None, target_centres_C: dict | None = None,
                radii: dict | None = None, generator_version: str = GENERATOR_VERSION) -> dict:
    """Assemble and validate a sample dict (see the module docstring for keys, units, frames)."""
    centrelines_C = centrelines_C or {}
    target_centres_C = target_centres_C or {}
    radii = radii or {}
    X = X_WC.GetAsMatrix4() if hasattr(X_WC, "GetAsMatrix4") else np.asarray(X_WC, np.float64)
    d = {"points": np.asarray(points, np.float32).reshape(-1, 3),
         "labels": np.asarray(labels, np.uint8).reshape(-1),
         "X_WC": np.asarray(X, np.float64).reshape(4, 4),
         "intrinsics": np.asarray(intrinsics, np.float64).reshape(6)}
    for v in VESSELS:
        d[f"centreline_{v}"] = np.asarray(centrelines_C.get(v, np.zeros((0, 3))), np.float64).reshape(-1, 3)
        d[f"target_centre_{v}"] = np.asarray(target_centres_C.get(v, np.full(3, np.nan)),
                                             np.float64).reshape(3)
        d[f"radius_{v}"] = np.float64(radii.get(v, np.nan))
    d["kind"] = np.str_(kind)
    d["generator_version"] = np.str_(generator_version)
    d["seed"] = np.int64(seed)
    d["phantom_seed"] = np.int64(phantom_seed)
    validate_sample(d)
    return d


def validate_sample(d: dict, name: str = "sample") -> None:
    """Raise SampleError (one line, naming ``name``) if ``d`` does not follow the format."""
    required = ["points", "labels", "X_WC", "intrinsics", "kind", "generator_version", "seed",
                "phantom_seed"] + [f"{k}_{v}" for v in VESSELS for k in ("centreline", "target_centre",
                                                                          "radius")]
    missing = [k for k in required if k not in d]
    if missing:
        raise SampleError(f"{name}: missing keys {missing}")
    p, lab = d["points"], d["labels"]
    if p.ndim != 2 or p.shape[1] != 3:
        raise SampleError(f"{name}: points must be (N, 3), got {p.shape}")
    if lab.shape != (len(p),):
        raise SampleError(f"{name}: labels must be ({len(p)},), got {lab.shape}")
    if not np.all(np.isfinite(p)):
        raise SampleError(f"{name}: points contain NaN or inf")
    if len(lab) and lab.max() >= NUM_CLASSES:
        raise SampleError(f"{name}: labels must be < {NUM_CLASSES}, got {lab.max()}")
    if str(d["kind"]) not in KINDS:
        raise SampleError(f"{name}: kind must be one of {KINDS}, got {str(d['kind'])!r}")


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def sample_bytes(d: dict) -> bytes:
    """The .npz bytes of a sample: deflated .npy entries in a fixed order with a fixed timestamp."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(d):
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_FIXED_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            arr = io.BytesIO()
            np.lib.format.write_array(arr, np.asanyarray(d[key]), allow_pickle=False)
            zf.writestr(info, arr.getvalue(), compresslevel=6)
    return buf.getvalue()


def write_sample(path: Path | str, d: dict) -> Path:
    """Validate and write a sample atomically (temporary file + rename). Returns the path."""
    path = Path(path)
    validate_sample(d, str(path))
    try:
        _atomic_write_bytes(path, sample_bytes(d))
    except OSError as e:
        raise SampleError(f"{path}: cannot write sample ({e.strerror or e})") from None
    return path


def load_sample(path: Path | str) -> dict:
    """Read a sample file into a dict of numpy values (strings as str, scalars as Python numbers)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise SampleError(f"{path}: not a readable sample ({e})") from None
    validate_sample(d, str(path))
    for k in ("kind", "generator_version"):
        d[k] = str(d[k])
    for k in ("seed", "phantom_seed"):
        d[k] = int(d[k])
    for v in VESSELS:
        d[f"radius_{v}"] = float(d[f"radius_{v}"])
    return d


def sample_paths(directory: Path | str) -> list[Path]:
    """The complete sample files of a folder, sorted by index."""
    return sorted(Path(directory).glob(f"{SAMPLE_PREFIX}[0-9]*.npz"), key=sample_index)


def class_counts(labels: np.ndarray) -> np.ndarray:
    """(7,) int64 points per class."""
    return np.bincount(np.asarray(labels, np.int64), minlength=NUM_CLASSES)[:NUM_CLASSES]


def write_manifest(path: Path | str, manifest: dict) -> Path:
    """Write a manifest JSON atomically."""
    path = Path(path)
    _atomic_write_bytes(path, (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    return path


class Dataset:
    """The samples of a folder, as a sequence of dicts (see :func:`load_sample`).

    Args:
        directory: folder with ``sample_*.npz`` files.
        three_labels: True maps labels to the 3-label view (0 background, 1 target duct, 2 target
            artery) with ``to_three_labels``, as used for phantom/real fine-tuning and testing;
            False keeps the 7 classes; None (default) picks True for phantom and real samples.
    """

    def __init__(self, directory: Path | str, three_labels: bool | None = None):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise SampleError(f"{self.directory}: dataset folder does not exist")
        self.paths = sample_paths(self.directory)
        self.three_labels = three_labels

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> dict:
        d = load_sample(self.paths[i])
        three = self.three_labels if self.three_labels is not None else d["kind"] in ("phantom", "real")
        if three:
            d["labels"] = to_three_labels(d["labels"]).astype(np.uint8)
        return d

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]
