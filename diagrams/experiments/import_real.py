"""``lapclip import-real``: real camera recordings with hand-labelled targets -> samples.

Input, as the paper's CloudCompare workflow leaves it:

* ``--clouds DIR``: one cloud per recording, ``<name>.ply`` or ``<name>.pcd``, in the camera frame;
* ``--labels DIR``: per recording the segmented target points, ``<name>_target1.ply`` (cystic duct ->
  label 1) and ``<name>_target2.ply`` (cystic artery -> label 2); a missing file means that target is
  not visible.

Every segment point is matched to its nearest cloud point (k-d tree) and accepted within
``--tolerance`` (default 0.5 mm): segment files exported by another tool are rarely bit-identical to
the cloud. Units are converted to metres: ``--units auto`` (default) takes millimetres when the
cloud's median distance from the camera exceeds 10 (a metre-scale bench scene is 0.3-2 m away).
The labelled cloud is then preprocessed (crop box about ``--crop-centre`` in the camera frame with
edge ``--crop-size``, the reference's values by default; outlier removal; RANSAC table removal; 3 mm
voxels with majority labels) and written as ``sample_<i>.npz`` (kind "real", labels 0/1/2, NaN
intrinsics and X_WC = identity unless ``--X-WC`` gives a 4x4 text file).

All recordings are read, matched and preprocessed before anything is written, so an error (NaN or
empty cloud, a segment that matches no cloud point, an unwritable output folder) leaves no partial
dataset; each error is one line naming the file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.pointcloud.config import PreprocessConfig
from lapclip.systems.pointcloud.preprocess import preprocess
from lapclip.systems.pointcloud.samples import (
    GENERATOR_VERSION,
    class_counts,
    make_sample,
    sample_name,
    write_manifest,
    write_sample,
)
from lapclip.systems.types import CLASS_NAMES, NUM_CLASSES, TARGET_ARTERY, TARGET_DUCT

CLOUD_SUFFIXES = (".ply", ".pcd")
# The reference's crop box of the real recordings (docs/reference/seed-code.md "Preprocessing"), camera frame, m.
REFERENCE_CROP_CENTRE = (-0.198, -0.093, 1.355)
REFERENCE_CROP_SIZE = 0.6
SEGMENTS = ((TARGET_DUCT, "_target1"), (TARGET_ARTERY, "_target2"))


class RealImportError(ValueError):
    """A bad input file or folder (the message names it)."""


def read_points(path: Path) -> np.ndarray:
    """(N, 3) float64 points of a PLY/PCD file, in the file's units; RealImportError naming the file."""
    import open3d as o3d
    if not path.is_file():
        raise RealImportError(f"{path}: no such file")
    try:
        pcd = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    except RuntimeError as e:
        raise RealImportError(f"{path}: cannot read ({e})") from None
    pts = np.asarray(pcd.points, np.float64)
    if len(pts) == 0:
        raise RealImportError(f"{path}: cloud is empty or not a PLY/PCD point cloud")
    bad = ~np.all(np.isfinite(pts), axis=1)
    if bad.any():
        raise RealImportError(f"{path}: {int(bad.sum())} of {len(pts)} points are NaN or inf")
    return pts


def unit_scale(points: np.ndarray, units: str, path: Path) -> float:
    """Factor to metres: 1 for 'm', 1e-3 for 'mm'; 'auto' decides by the median range (> 10 -> mm)."""
    if units == "m":
        return 1.0
    if units == "mm":
        return 1e-3
    if units != "auto":
        raise RealImportError(f"--units must be auto, m or mm, got {units!r}")
    r = float(np.median(np.linalg.norm(points, axis=1)))
    return 1e-3 if r > 10.0 else 1.0


def match_segment(cloud: np.ndarray, segment: np.ndarray, tolerance: float) -> tuple[np.ndarray, float]:
    """Cloud indices matched by segment points (nearest neighbour within ``tolerance``, m).

    Returns (unique matched cloud indices, fraction of segment points that matched).
    """
    from scipy.spatial import cKDTree
    d, idx = cKDTree(cloud).query(segment, k=1, distance_upper_bound=tolerance)
    ok = np.isfinite(d)
    return np.unique(idx[ok]), float(ok.mean()) if len(ok) else 0.0


def label_recording(cloud_path: Path, labels_dir: Path, units: str, tolerance: float,
                    min_match: float = 0.5) -> tuple[np.ndarray, np.ndarray, dict]:
    """Read one recording and its segment files: points (N, 3) m, labels (N,) uint8 0/1/2, info."""
    pts = read_points(cloud_path)
    scale = unit_scale(pts, units, cloud_path)
    pts = pts * scale
    labels = np.zeros(len(pts), np.uint8)
    info = {"cloud": cloud_path.name, "units": "mm" if scale != 1.0 else "m", "raw_points": len(pts)}
    for label, suffix in SEGMENTS:
        seg_path = labels_dir / f"{cloud_path.stem}{suffix}.ply"
        if not seg_path.exists():
            info[f"target{label}"] = None
            continue
        seg = read_points(seg_path) * scale
        idx, frac = match_segment(pts, seg, tolerance)
        if len(idx) == 0:
            raise RealImportError(f"{seg_path}: none of its {len(seg)} points lies within "
                               f"{tolerance * 1e3:.2f} mm of a point of {cloud_path.name} "
                               "(wrong cloud, units or frame?)")
        if frac < min_match:
            raise RealImportError(f"{seg_path}: only {frac:.0%} of its points match {cloud_path.name} "
                               f"within {tolerance * 1e3:.2f} mm")
        labels[idx] = label
        info[f"target{label}"] = {"file": seg_path.name, "segment_points": len(seg),
                                  "matched_fraction": round(frac, 4), "labelled_points": len(idx)}
    return pts, labels, info


def recording_files(clouds: Path) -> list[Path]:
    """The recordings of a folder: its PLY/PCD clouds, less the target segments kept beside them
    (``<name>_target1`` / ``_target2``); a recording whose own name holds "_target" is one."""
    suffixes = tuple(s for _, s in SEGMENTS)
    return sorted(p for p in Path(clouds).iterdir()
                  if p.suffix.lower() in CLOUD_SUFFIXES and not p.stem.endswith(suffixes))


def import_real(clouds: Path, labels: Path, out: Path, units: str = "auto", tolerance: float = 5e-4,
                config: PreprocessConfig | None = None, X_WC: RigidTransform | None = None) -> dict:
    """Import every cloud of ``clouds`` (see the module docstring); returns the manifest."""
    clouds, labels, out = Path(clouds), Path(labels), Path(out)
    for d, what in ((clouds, "--clouds"), (labels, "--labels")):
        if not d.is_dir():
            raise RealImportError(f"{d}: {what} folder does not exist")
    files = recording_files(clouds)
    if not files:
        raise RealImportError(f"{clouds}: no .ply or .pcd clouds")
    if config is None:
        c = np.asarray(REFERENCE_CROP_CENTRE)
        config = PreprocessConfig(crop_frame="C", crop_min=list(c - REFERENCE_CROP_SIZE / 2),
                                  crop_max=list(c + REFERENCE_CROP_SIZE / 2),
                                  plane_max_tilt_deg=90.0, plane_height_min=0.0, plane_height_max=0.0)
    X_WC = X_WC or RigidTransform()
    if out.is_dir() and (any(out.glob("sample_*.npz")) or (out / "manifest.json").exists()):
        raise RealImportError(f"{out}: already holds a dataset; import into an empty folder (datasets never mix)")
    expected = {f"{p.stem}{suffix}.ply" for p in files for _, suffix in SEGMENTS}
    cloud_names = {p.name for p in files}
    stray = sorted(p.name for p in labels.iterdir()
                   if p.suffix.lower() in CLOUD_SUFFIXES and p.name not in expected and p.name not in cloud_names)
    if stray:
        raise RealImportError(f"{labels}: {stray[0]} matches no recording's target name"
                              + (f" (and {len(stray) - 1} more)" if len(stray) > 1 else "")
                              + "; expected <cloud name>_target1.ply (duct) or <cloud name>_target2.ply (artery)")
    samples, infos, warnings = [], [], []
    for i, path in enumerate(files):
        pts, lab, info = label_recording(path, labels, units, tolerance)
        p, l = preprocess(pts, lab, X_WC, config)
        if len(p) == 0:
            raise RealImportError(f"{path}: no points left after preprocessing (crop box misses the cloud?)")
        info["points"] = len(p)
        info["sample"] = sample_name(i)
        if not np.isin(l, (TARGET_DUCT, TARGET_ARTERY)).any():
            warnings.append(f"{path.name}: no target points (no {path.stem}_target1.ply or _target2.ply in "
                            f"{labels}, or none survived preprocessing)")
        samples.append(make_sample(p, l, X_WC, [np.nan] * 6, "real", seed=-1))
        infos.append(info)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RealImportError(f"{out}: cannot create output folder ({e.strerror or e})") from None
    written = []
    try:
        for i, s in enumerate(samples):
            written.append(write_sample(out / sample_name(i), s))
    except (OSError, ValueError) as e:
        for p in written:  # nothing half-written
            p.unlink(missing_ok=True)
        raise RealImportError(str(e)) from None
    counts = sum(class_counts(s["labels"]) for s in samples)
    total = int(counts.sum())
    manifest = {"format": "lapclip-samples/1", "generator_version": GENERATOR_VERSION, "kind": "real",
                "count": len(samples), "recordings": infos,
                "class_counts": {CLASS_NAMES[k]: int(counts[k]) for k in range(NUM_CLASSES)},
                "class_frequencies": {CLASS_NAMES[k]: (float(counts[k]) / total if total else 0.0)
                                      for k in range(NUM_CLASSES)},
                "tolerance_m": tolerance, "warnings": warnings}
    write_manifest(out / "manifest.json", manifest)
    for w in warnings:  # after everything succeeded, so an error stays the only line
        print(f"lapclip import-real: warning: {w}", file=sys.stderr)
    return manifest
