"""Camera-to-world calibration from point pairs (hand-eye by touching points).

The bench procedure: touch N >= 3 well-spread points (e.g. the tips of a calibration plate's cones) with
the clip applier's tip, read p_W from the robot's forward kinematics, and find the same points in the
camera's cloud (p_C). The rigid transform X_WC minimizing sum |X_WC p_C - p_W|^2 has a closed form
(Arun, Huang and Blostein 1987): the rotation from the SVD of the cross-covariance of the centred point
sets, with the reflection case corrected, and the translation from the centroids.

A pairs file is CSV with a header naming the six columns ``x_C, y_C, z_C, x_W, y_W, z_W`` (metres, any
order, extra columns ignored) or, without a header, exactly those six columns in that order.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

COLUMNS = ("x_C", "y_C", "z_C", "x_W", "y_W", "z_W")
# Both point sets must spread at least this far (m, RMS about the centroid) along their second
# principal axis: collinear points leave the rotation about their line undetermined.
MIN_SPREAD_M = 0.005


class CalibrationError(ValueError):
    """Unusable point pairs (one line)."""


@dataclass(frozen=True)
class Calibration:
    """Result of :func:`fit_camera_pose`.

    Attributes:
        X_WC: camera pose in W.
        residuals_m: (N,) |X_WC p_C - p_W| per pair, metres.
    """

    X_WC: RigidTransform
    residuals_m: np.ndarray

    @property
    def rms_mm(self) -> float:
        return float(1e3 * np.sqrt(np.mean(self.residuals_m ** 2)))

    @property
    def max_mm(self) -> float:
        return float(1e3 * np.max(self.residuals_m))

    def camera_config_yaml(self) -> str:
        """The scenario snippet that sets this pose (CameraConfig.position and rpy_deg)."""
        p = self.X_WC.translation()
        rpy = np.degrees(RollPitchYaw(self.X_WC.rotation()).vector())
        fmt = ", ".join
        return (f"camera:\n  position: [{fmt(f'{v:.6f}' for v in p)}]\n"
                f"  rpy_deg: [{fmt(f'{v:.6f}' for v in rpy)}]\n")

    def to_json(self) -> dict:
        return {"X_WC": self.X_WC.GetAsMatrix4().tolist(), "n_pairs": int(len(self.residuals_m)),
                "rms_mm": self.rms_mm, "max_mm": self.max_mm,
                "residuals_mm": [float(1e3 * r) for r in self.residuals_m],
                "position": self.X_WC.translation().tolist(),
                "rpy_deg": np.degrees(RollPitchYaw(self.X_WC.rotation()).vector()).tolist()}


def _spread(p: np.ndarray) -> float:
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return float(s[1] / np.sqrt(len(p))) if len(s) > 1 else 0.0


def fit_camera_pose(p_C, p_W) -> Calibration:
    """Least-squares X_WC with X_WC p_C ~ p_W.

    Args:
        p_C: (N, 3) points in the camera frame, m. p_W: (N, 3) the same points in W, m.
    Raises:
        CalibrationError: fewer than 3 pairs, mismatched shapes, NaN/inf, or (nearly) collinear points.
    """
    a = np.asarray(p_C, float)
    b = np.asarray(p_W, float)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape:
        raise CalibrationError(f"point pairs must be two (N, 3) arrays of equal shape, got {a.shape} and {b.shape}")
    if len(a) < 3:
        raise CalibrationError(f"{len(a)} point pairs; at least 3 non-collinear pairs are needed")
    bad = ~(np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1))
    if bad.any():
        raise CalibrationError(f"pair {int(np.flatnonzero(bad)[0]) + 1} has a NaN/inf coordinate")
    for name, p in (("camera", a), ("world", b)):
        if _spread(p) < MIN_SPREAD_M:
            raise CalibrationError(f"the {name} points are (nearly) collinear (second-axis spread "
                                   f"{_spread(p) * 1e3:.2f} mm < {MIN_SPREAD_M * 1e3:.0f} mm)")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    t = cb - R @ ca
    X = RigidTransform(RotationMatrix(R), t)
    res = np.linalg.norm(a @ R.T + t - b, axis=1)
    return Calibration(X_WC=X, residuals_m=res)


# Largest plausible coordinate of a calibration point, m.
MAX_COORDINATE_M = 5.0


def read_pairs(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(p_C, p_W) from a pairs CSV (module docstring). Raises CalibrationError with the file and line."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such file")
    with path.open(newline="") as f:
        rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise CalibrationError(f"{path}: no point pairs")
    head = [c.strip() for c in rows[0]]
    if any(c in COLUMNS for c in head):
        missing = [c for c in COLUMNS if c not in head]
        if missing:
            raise CalibrationError(f"{path}: header lacks column(s) {', '.join(missing)}")
        cols, body, first = [head.index(c) for c in COLUMNS], rows[1:], 2
    else:
        cols, body, first = list(range(6)), rows, 1
    data = np.empty((len(body), 6))
    for i, r in enumerate(body):
        try:
            data[i] = [float(r[c]) for c in cols]
        except (ValueError, IndexError):
            raise CalibrationError(f"{path}:{i + first}: expected six numbers {', '.join(COLUMNS)}, "
                                   f"got {','.join(r)!r}") from None
    # Metres: a bench camera sees points 0.3-2 m away and the robot reaches ~0.9 m, so a coordinate
    # beyond MAX_COORDINATE_M is a unit mistake (millimetres), not a far point.
    far = np.abs(data) > MAX_COORDINATE_M
    if far.any():
        i = int(np.flatnonzero(far.any(axis=1))[0])
        raise CalibrationError(f"{path}:{i + first}: coordinate {data[i][far[i]][0]:g} is over "
                               f"{MAX_COORDINATE_M:g} m away: the pairs must be in metres (millimetres? "
                               "divide by 1000)")
    return data[:, :3], data[:, 3:]
