"""Implicit organ surfaces of the phantom grammar: sums of ellipsoidal metaballs plus smoothed noise.

A field ``f(p) = sum_k w_k exp(-|S_k^-1 R_k^T (p - c_k)|^2) + noise(p)`` (metres in, unitless out) is
meshed at the level ``ISO`` (= e^-1: a lone ball of weight 1 has its surface on its ellipsoid) as the
outermost crossing along rays from a centre inside the field, one ray per icosphere vertex, refined by
bisection and smoothed over the sphere's neighbours. The result is star-shaped about that centre, so it
is always a closed, outward-wound surface that cannot intersect itself, whatever the balls and the noise
(concavities seen edge-on from the centre are bridged). Plain numpy, a few tens of milliseconds per organ.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from lapclip.models.phantom.mesh import TriMesh, icosphere

ISO = float(np.exp(-1.0))
# Samples along each ray before bisection, and bisection steps.
RAY_SAMPLES = 40
BISECTIONS = 10


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation matrix (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


@dataclass
class Ball:
    """One ellipsoidal metaball: centre (3,) m, rotation (3, 3), semi-axes (3,) m, weight."""

    centre: np.ndarray
    R: np.ndarray
    semi: np.ndarray
    weight: float = 1.0


class ImplicitField:
    """Sum of metaballs plus a smooth noise (a few random plane waves of the given amplitude, in field units).

    Args:
        balls: the metaballs.
        rng: draws the noise (direction, wavelength, phase of each wave), in a fixed order.
        noise: amplitude of the noise in field units (0: none; 0.05-0.2 gives bumps).
        wavelength: (min, max) wavelength of the noise waves, m.
        waves: number of waves.
    """

    def __init__(self, balls: list[Ball], rng: np.random.Generator, noise: float = 0.0,
                 wavelength: tuple[float, float] = (0.02, 0.08), waves: int = 6):
        if not balls:
            raise ValueError("an implicit field needs at least one ball")
        self.balls = balls
        self._c = np.stack([b.centre for b in balls])
        self._A = np.stack([b.R / np.asarray(b.semi, float)[None, :] for b in balls])  # p -> local / semi
        self._w = np.array([b.weight for b in balls], float)
        k = rng.normal(size=(waves, 3))
        k /= np.linalg.norm(k, axis=1, keepdims=True)
        self._k = k * (2.0 * np.pi / rng.uniform(wavelength[0], wavelength[1], waves))[:, None]
        self._phi = rng.uniform(0.0, 2.0 * np.pi, waves)
        self._a = noise * rng.uniform(0.4, 1.0, waves) / np.sqrt(waves)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float).reshape(-1, 3)
        out = np.zeros(len(p))
        for c, A, w in zip(self._c, self._A, self._w):
            q = (p - c) @ A
            out += w * np.exp(-np.einsum("ij,ij->i", q, q))
        if len(self._a):
            out += np.sin(p @ self._k.T + self._phi) @ self._a
        return out

    def inside(self, p: np.ndarray) -> np.ndarray:
        return self(p) >= ISO

    def reach(self, centre: np.ndarray) -> float:
        """A distance from ``centre`` beyond which the field is below the level (m)."""
        far = np.linalg.norm(self._c - centre, axis=1) + 2.2 * np.array([np.max(b.semi) for b in self.balls])
        return float(np.max(far))


@functools.lru_cache(maxsize=4)
def _sphere_neighbours(level: int) -> tuple[np.ndarray, np.ndarray]:
    """(index, neighbour) pairs of the icosphere's vertex graph, and each vertex's neighbour count."""
    f = icosphere(level).faces
    pairs = np.unique(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]],
                                      f[:, [1, 0]], f[:, [2, 1]], f[:, [0, 2]]]), axis=0)
    return pairs, np.bincount(pairs[:, 0])


def star_mesh(field: ImplicitField, centre: np.ndarray, name: str, level: int = 4, smooth: int = 2,
              min_radius: float = 5e-4) -> TriMesh:
    """The field's level surface as seen from ``centre`` (which must lie inside): per icosphere direction the
    outermost crossing along the ray, bisected, then ``smooth`` passes of neighbour averaging of the radius.

    Raises:
        ValueError: ``centre`` is not inside the field.
    """
    centre = np.asarray(centre, float)
    if not field.inside(centre[None])[0]:
        raise ValueError(f"{name}: the ray centre is outside the implicit surface")
    sph = icosphere(level)
    d = sph.vertices
    t_max = field.reach(centre)
    t = np.linspace(0.0, t_max, RAY_SAMPLES)
    pts = centre[None, None, :] + t[None, :, None] * d[:, None, :]
    inside = field.inside(pts.reshape(-1, 3)).reshape(len(d), RAY_SAMPLES)
    last = RAY_SAMPLES - 1 - np.argmax(inside[:, ::-1], axis=1)  # outermost inside sample per ray
    lo = t[last]
    hi = np.where(last < RAY_SAMPLES - 1, t[np.minimum(last + 1, RAY_SAMPLES - 1)], t_max)
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        ok = field.inside(centre[None] + mid[:, None] * d)
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    r = np.maximum(0.5 * (lo + hi), min_radius)
    if smooth:
        pairs, count = _sphere_neighbours(level)
        for _ in range(smooth):
            r = 0.5 * r + 0.5 * np.bincount(pairs[:, 0], weights=r[pairs[:, 1]], minlength=len(r)) / count
    return TriMesh(centre[None] + r[:, None] * d, sph.faces.copy(), name)


def blob_chain(rng: np.random.Generator, points: np.ndarray, radii: np.ndarray, flatten: float = 1.0,
               jitter: float = 0.15) -> list[Ball]:
    """Metaballs along a polyline (a gallbladder's axis, a liver lobe): one per point, its radius from
    ``radii`` (m) with U[1 - jitter, 1 + jitter] per axis, flattened along P's z by ``flatten``."""
    balls = []
    for p, r in zip(np.asarray(points, float), np.asarray(radii, float)):
        semi = r * rng.uniform(1.0 - jitter, 1.0 + jitter, 3) * np.array([1.0, 1.0, flatten])
        yaw = rng.uniform(0.0, 2.0 * np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        balls.append(Ball(p, np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), semi, 1.0))
    return balls
