"""A Zivid-like noise model for rendered depth images.

Structured-light cameras such as the Zivid One+ M are very precise (< 0.1 mm) but lose returns in
characteristic places. :func:`apply_depth_noise` reproduces, in this order, on a depth image (H, W)
float32 m (NaN = no return):

1. *Grazing angles*: pixels whose surface normal (estimated from the depth image as the cross product
   of one-sided differences of the back-projected points, taking per axis the shorter of the forward
   and backward difference, so a pixel beside a depth discontinuity takes its normal from its own
   surface and the result does not depend on the image resolution) makes more than
   ``grazing_angle_deg`` with the viewing ray are dropped.
2. *Specular spots*: Poisson(``specular_spots_mean``) blobs are dropped, centred on pixels whose
   surface faces the camera (normal within ``specular_angle_deg`` of the ray, where a highlight is
   seen), with a radius U[``specular_radius_min``, ``specular_radius_max``] m on the surface.
3. *Precision*: the range along each ray gets Gaussian noise of std ``depth_sigma`` (m).
4. *Outliers*: a fraction ``outlier_fraction`` of the remaining pixels move along their ray by
   U[-``outlier_max_offset``, ``outlier_max_offset``] m (flying pixels).

Deterministic given the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import numpy as np

from lapclip.systems.pointcloud.config import NoiseConfig


def _native():
    from lapclip.systems.native import kernels

    return kernels()


def incidence_cosine(depth: np.ndarray, K: np.ndarray, native: bool = True) -> np.ndarray:
    """|cos| of the angle between the estimated surface normal and the viewing ray, per pixel.

    Args:
        depth: (H, W) float depth, m (NaN = no return). K: (3, 3) pinhole matrix.
        native: by the C++ kernel where it is built (the same values); False: numpy's operators.

    Returns:
        (H, W) float32 in [0, 1]; 0 where the normal cannot be estimated (image border, missing
        neighbours).
    """
    h, w = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = np.asarray(depth, np.float32)
    kern = _native() if native else None
    if kern is not None:  # the same image bit for bit, in one pass (native/cloud_kernels.cpp)
        return kern.incidence_cosine(z, float(fx), float(fy), float(cx), float(cy))
    u = ((np.arange(w, dtype=np.float32) + 0.5 - cx) / fx)[None, :]  # pixel centres at +0.5
    v = ((np.arange(h, dtype=np.float32) + 0.5 - cy) / fy)[:, None]
    X, Y = u * z, v * z
    c = np.zeros((h, w), np.float32)
    P = (X, Y, z)

    def one_sided(axis):
        """Per interior pixel, the forward or backward difference along ``axis``, whichever is shorter
        (so a pixel next to a depth discontinuity takes its tangent from its own surface). The backward
        difference at a pixel is the forward one of its neighbour: each is computed once."""
        if axis == 1:
            d = [q[1:-1, 1:] - q[1:-1, :-1] for q in P]
        else:
            d = [q[1:, 1:-1] - q[:-1, 1:-1] for q in P]
        with np.errstate(invalid="ignore"):
            n2 = d[0] * d[0]
            n2 += d[1] * d[1]
            n2 += d[2] * d[2]
        if axis == 1:
            f2, b2, fwd, bwd = n2[:, 1:], n2[:, :-1], [x[:, 1:] for x in d], [x[:, :-1] for x in d]
        else:
            f2, b2, fwd, bwd = n2[1:], n2[:-1], [x[1:] for x in d], [x[:-1] for x in d]
        with np.errstate(invalid="ignore"):
            use_f = f2 < b2
            use_f |= ~np.isfinite(b2)
        return [np.where(use_f, f, bk) for f, bk in zip(fwd, bwd)]

    ax, ay, az = one_sided(1)
    bx, by, bz = one_sided(0)
    nx = ay * bz - az * by
    ny = az * bx - ax * bz
    nz = ax * by - ay * bx
    ru, rv = np.broadcast_to(u[:, 1:-1], nx.shape), np.broadcast_to(v[1:-1, :], nx.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        dot = np.abs(nx * ru + ny * rv + nz)
        norm = np.sqrt((nx * nx + ny * ny + nz * nz) * (ru * ru + rv * rv + 1.0))
        c[1:-1, 1:-1] = dot / norm
    return np.nan_to_num(c, nan=0.0, posinf=0.0, neginf=0.0)


def apply_depth_noise(depth: np.ndarray, K: np.ndarray, config: NoiseConfig,
                      rng: np.random.Generator) -> np.ndarray:
    """Return a noisy copy of ``depth`` (H, W) float32 m (NaN = no return); see the module docstring."""
    out = np.array(depth, np.float32, copy=True)
    if not config.enabled:
        return out
    valid = np.isfinite(out) & (out > 0)
    out[~valid] = np.nan
    cos = incidence_cosine(out, K)
    # 1. grazing angles
    drop = valid & (cos < np.cos(np.radians(config.grazing_angle_deg)))
    # 2. specular spots where the surface faces the camera
    n_spots = rng.poisson(config.specular_spots_mean) if config.specular_spots_mean > 0 else 0
    facing = np.flatnonzero((valid & (cos > np.cos(np.radians(config.specular_angle_deg)))).ravel())
    h, w = out.shape
    if n_spots and len(facing):
        centres = rng.choice(facing, size=min(n_spots, len(facing)), replace=False)
        radii_m = rng.uniform(config.specular_radius_min, config.specular_radius_max, len(centres))
        for c, r_m in zip(centres, radii_m):
            v0, u0 = divmod(int(c), w)
            r_px = r_m * K[0, 0] / float(out[v0, u0])
            ri = int(np.ceil(r_px))
            v_lo, v_hi = max(0, v0 - ri), min(h, v0 + ri + 1)
            u_lo, u_hi = max(0, u0 - ri), min(w, u0 + ri + 1)
            vv, uu = np.mgrid[v_lo:v_hi, u_lo:u_hi]
            drop[v_lo:v_hi, u_lo:u_hi] |= (vv - v0) ** 2 + (uu - u0) ** 2 <= r_px ** 2
    keep = valid & ~drop
    out[~keep] = np.nan
    # 3. range noise along the ray: z' = z (1 + delta / range), range = z |ray|
    idx = np.flatnonzero(keep.ravel())
    flat = out.reshape(-1)
    # |ray| per pixel from the separable pixel directions (one image-wide pass, then the kept pixels')
    ru = ((np.arange(w).astype(np.float32) + 0.5 - K[0, 2]) / K[0, 0])[None, :]
    rv = ((np.arange(h).astype(np.float32) + 0.5 - K[1, 2]) / K[1, 1])[:, None]
    ray_norm = np.sqrt(ru * ru + rv * rv + 1.0).astype(np.float32).reshape(-1)[idx]
    z = flat[idx]
    delta = rng.normal(0.0, config.depth_sigma, len(idx)).astype(np.float32)
    # 4. outliers
    n_out = int(round(config.outlier_fraction * len(idx)))
    if n_out:
        which = rng.choice(len(idx), size=n_out, replace=False)
        delta[which] += rng.uniform(-config.outlier_max_offset, config.outlier_max_offset,
                                    n_out).astype(np.float32)
    flat[idx] = z * (1.0 + delta / (z * ray_norm))
    return out
