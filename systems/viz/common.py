"""Class palette and curve sampling shared by the Meshcat drawing, the MCAP logger and figures.

The palette (RGB in [0, 1], one row per class id of docs/architecture.md "Classes"):

==  ==============  =================  =========
id  class           colour             hex
==  ==============  =================  =========
0   background      grey               #999999
1   target duct     cyan               #00bfff
2   target artery   magenta            #f226d9
3   gallbladder     dark blue          #4040cc
4   fatty tissue    yellow             #ffd94c
5   duct, other     pale cyan          #99e6ff
6   artery, other   pale magenta       #f2a6e6
==  ==============  =================  =========

The two targets are drawn in colours the scene has nowhere else (the phantom's liver and artery meshes
are red-brown, its gallbladder olive, its duct cream, its fat yellow), so duct, artery and the rest stay
apart in the live view and the figures. Any other label (e.g. 255, "unknown") is drawn white
(``UNKNOWN_COLOR_RGB``).
"""

from __future__ import annotations

import numpy as np

from lapclip.systems.types import NUM_CLASSES

# (7, 3) float RGB in [0, 1], indexed by class id.
CLASS_COLORS_RGB = np.array([
    [0.60, 0.60, 0.60],   # 0 background
    [0.00, 0.75, 1.00],   # 1 target duct
    [0.95, 0.15, 0.85],   # 2 target artery
    [0.25, 0.25, 0.80],   # 3 gallbladder
    [1.00, 0.85, 0.30],   # 4 fatty tissue
    [0.60, 0.90, 1.00],   # 5 cystic duct outside the target region
    [0.95, 0.65, 0.90],   # 6 cystic artery outside the target region
], dtype=np.float64)
assert CLASS_COLORS_RGB.shape == (NUM_CLASSES, 3)
UNKNOWN_COLOR_RGB = np.array([1.0, 1.0, 1.0])
# Label written for points whose class is not known (e.g. a real cloud without ground truth).
UNKNOWN_LABEL = 255
CLASS_COLORS_HEX = tuple("#{:02x}{:02x}{:02x}".format(*(int(round(255 * c)) for c in rgb)) for rgb in CLASS_COLORS_RGB)


def class_colors(labels: np.ndarray) -> np.ndarray:
    """Per-point colours for class labels.

    Args:
        labels: (N,) integer class ids.
    Returns:
        (N, 3) float64 RGB in [0, 1]; labels outside 0..6 get ``UNKNOWN_COLOR_RGB``.
    """
    labels = np.asarray(labels).astype(np.int64).reshape(-1)
    out = np.tile(UNKNOWN_COLOR_RGB, (len(labels), 1))
    known = (labels >= 0) & (labels < NUM_CLASSES)
    out[known] = CLASS_COLORS_RGB[labels[known]]
    return out


def sample_curve(curve, n: int = 100) -> np.ndarray | None:
    """Sample a vessel curve as a polyline.

    Accepts, in this order: None (returns None); a (K, 3) array (returned as float64, n ignored); an object
    with ``sample(n)`` or ``points(n)`` returning (n, 3); an object with ``evaluate(s)`` by arc length s (m)
    and a ``length`` (attribute or method).

    Returns:
        (K, 3) float64 points in the curve's own frame (metres), or None for a missing curve.
    Raises:
        TypeError: for an object that offers none of these.
    """
    if curve is None:
        return None
    if isinstance(curve, (np.ndarray, list, tuple)):
        pts = np.asarray(curve, dtype=np.float64)
    elif hasattr(curve, "sample"):
        pts = np.asarray(curve.sample(n), dtype=np.float64)
    elif hasattr(curve, "points"):
        pts = np.asarray(curve.points(n), dtype=np.float64)
    elif hasattr(curve, "evaluate") and hasattr(curve, "length"):
        length = curve.length() if callable(curve.length) else curve.length
        s_all = np.linspace(0.0, float(length), n)
        try:
            pts = np.asarray(curve.evaluate(s_all), dtype=np.float64)
        except (TypeError, ValueError):
            pts = None
        if pts is None or pts.shape != (n, 3):  # a scalar-only evaluate
            pts = np.asarray([np.asarray(curve.evaluate(s), dtype=np.float64).reshape(3) for s in s_all])
    else:
        raise TypeError(f"cannot sample a curve of type {type(curve).__name__}: "
                        "expected a (K, 3) array or an object with sample(n), points(n) or evaluate(s)/length")
    pts = pts.reshape(-1, 3)
    return pts
