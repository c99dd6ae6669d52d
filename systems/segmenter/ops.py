"""Point-cloud operators in plain torch (CPU and CUDA alike): kNN, farthest-point sampling, scatter, interpolation.

Batching convention: **padded fixed-N batches**. A batch is a dense tensor ``pos`` of shape (B, N, 3) and
features (B, N, C); every cloud of a batch has the same number of points N (the training dataset resamples
each cloud to N points; at inference a batch holds one cloud of any N). Sub-sampled levels keep a fixed
count M = ceil(N * ratio) per cloud, so all neighbourhood structures are dense index tensors (B, M, k) and
"scatter over a neighbourhood" becomes a gather plus a reduction over the k axis. This avoids the packed
``offset`` bookkeeping and keeps every operator vectorized over the batch.

``scatter_max`` / ``scatter_mean`` (torch.scatter_reduce) are provided for packed data (e.g. voxel grids).

Everything here is deterministic: no random starts, ties broken by index.
"""

from __future__ import annotations

import math

import torch

# Largest number of distance entries computed at once by knn (B * chunk * N); bounds memory (~64 MB fp32).
KNN_CHUNK_ELEMENTS = 16_000_000


def index_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather per-cloud rows.

    Args:
        x: (B, N, C) values.
        idx: (B, ...) int64 indices into N, or (1, ...): the same indices for every cloud of x (test-time
            views sharing one structure).
    Returns:
        (B, ..., C) gathered values.
    """
    B, N, C = x.shape
    if idx.shape[0] != B:
        if idx.shape[0] != 1:
            raise ValueError(f"index_points: {idx.shape[0]} index rows for {B} clouds")
        return torch.index_select(x, 1, idx.reshape(-1)).reshape(B, *idx.shape[1:], C)
    if B == 1:  # one cloud: no offsets to add
        return torch.index_select(x.reshape(N, C), 0, idx.reshape(-1)).reshape(*idx.shape, C)
    off = (torch.arange(B, device=x.device) * N).view(B, *([1] * (idx.dim() - 1)))
    # index_select on the flattened batch is several times faster on CPU than gather with an expanded index.
    return torch.index_select(x.reshape(B * N, C), 0, (idx + off).reshape(-1)).reshape(*idx.shape, C)


def knn(query: torch.Tensor, ref: torch.Tensor, k: int, *, chunk_elements: int = KNN_CHUNK_ELEMENTS
        ) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest neighbours of each query point among the reference points of the same cloud.

    Args:
        query: (B, M, 3) positions.
        ref: (B, N, 3) positions, N >= k.
        k: number of neighbours.
        chunk_elements: the query axis is split so that at most this many distances exist at once.
    Returns:
        idx (B, M, k) int64 indices into ref, nearest first; dist2 (B, M, k) squared distances.
    """
    B, M, _ = query.shape
    N = ref.shape[1]
    if k > N:
        raise ValueError(f"knn: k = {k} > {N} reference points")
    step = max(1, chunk_elements // max(1, B * N))
    idx_parts, d_parts = [], []
    ref_sq = (ref * ref).sum(-1)  # (B, N)
    for s in range(0, M, step):
        q = query[:, s:s + step]
        # |q - r|^2 = |q|^2 - 2 q.r + |r|^2 via one batched matmul (what cdist does for large inputs).
        d2 = (q * q).sum(-1, keepdim=True) - 2.0 * torch.bmm(q, ref.transpose(1, 2)) + ref_sq.unsqueeze(1)
        d, i = torch.topk(d2, k, dim=-1, largest=False, sorted=True)
        idx_parts.append(i)
        d_parts.append(d.clamp_min(0.0))
    return torch.cat(idx_parts, 1), torch.cat(d_parts, 1)


def knn_graph(pos: torch.Tensor, k: int, *, self_loop: bool = True) -> torch.Tensor:
    """Neighbourhood of every point of a cloud.

    Args:
        pos: (B, N, 3).
        k: neighbours other than the point itself.
        self_loop: prepend the point itself (index column 0), giving k + 1 columns.
    Returns:
        (B, N, k + 1) or (B, N, k) int64 indices.
    """
    N = pos.shape[1]
    kk = min(k + 1, N)
    idx, _ = knn(pos, pos, kk)
    # Column 0 is the point itself (distance 0) unless duplicates exist; force it, drop it from the rest.
    self_idx = torch.arange(N, device=pos.device).view(1, N, 1).expand(pos.shape[0], N, 1)
    is_self = idx == self_idx
    # Keep the k nearest columns that are not the point itself.
    order = torch.argsort(is_self.to(torch.int8), dim=-1, stable=True)
    others = torch.gather(idx, -1, order)[..., : kk - 1]
    if kk - 1 < k:  # tiny clouds: repeat the nearest neighbour
        pad = others[..., :1].expand(-1, -1, k - (kk - 1)) if kk > 1 else self_idx.expand(-1, -1, k)
        others = torch.cat([others, pad], -1)
    return torch.cat([self_idx, others], -1) if self_loop else others


def farthest_point_sample(pos: torch.Tensor, m: int) -> torch.Tensor:
    """Farthest-point sampling, vectorized over the batch (the loop runs over the m samples only).

    Deterministic: the first sample is the point farthest from the cloud's centroid; ties go to the lower index.

    Args:
        pos: (B, N, 3).
        m: samples per cloud, 1 <= m <= N.
    Returns:
        (B, m) int64 indices.
    """
    B, N, _ = pos.shape
    if not 1 <= m <= N:
        raise ValueError(f"farthest_point_sample: m = {m} not in [1, {N}]")
    out = torch.empty(B, m, dtype=torch.long, device=pos.device)
    centroid = pos.mean(1, keepdim=True)
    cur = ((pos - centroid) ** 2).sum(-1).argmax(-1)  # (B,)
    mind = torch.full((B, N), float("inf"), device=pos.device, dtype=pos.dtype)
    ar = torch.arange(B, device=pos.device)
    for i in range(m):
        out[:, i] = cur
        d = ((pos - pos[ar, cur].unsqueeze(1)) ** 2).sum(-1)
        mind = torch.minimum(mind, d)
        cur = mind.argmax(-1)
    return out


def morton_codes(pos: torch.Tensor, bits: int = 10) -> torch.Tensor:
    """Z-order (Morton) code of each point in its cloud's bounding box.

    Args:
        pos: (B, N, 3).
        bits: bits per axis (<= 20).
    Returns:
        (B, N) int64 codes.
    """
    lo = pos.amin(1, keepdim=True)
    span = (pos.amax(1, keepdim=True) - lo).amax(-1, keepdim=True).clamp_min(1e-9)
    return _morton_from_grid(pos, lo, span, bits)


def morton_subsample(pos: torch.Tensor, m: int, serial: Serialization | None = None) -> torch.Tensor:
    """Deterministic, spatially even sub-sampling: sort by Morton code and take m evenly strided points.

    A cheap stand-in for farthest-point sampling at full resolution (O(N log N), no loop over samples).

    Args:
        pos: (B, N, 3).
        m: samples per cloud, 1 <= m <= N.
        serial: pos's Serialization on its bounding cube (its first curve is this Z-order), if at hand.
    Returns:
        (B, m) int64 indices.
    """
    N = pos.shape[1]
    if not 1 <= m <= N:
        raise ValueError(f"morton_subsample: m = {m} not in [1, {N}]")
    order = serial.sorted(0)[1] if serial is not None else torch.argsort(morton_codes(pos), dim=1, stable=True)
    pick = torch.floor((torch.arange(m, device=pos.device, dtype=torch.float64) + 0.5) * (N / m)).to(torch.long)
    return order[:, pick.clamp_max(N - 1)]


def subsample_count(n: int, ratio: float) -> int:
    """Points kept when sub-sampling n points by ratio (at least 1)."""
    return max(1, int(math.ceil(n * ratio)))


def scatter_max(src: torch.Tensor, index: torch.Tensor, dim_size: int) -> torch.Tensor:
    """Max of the rows of src that share an index (packed data).

    Args:
        src: (P, C) values.
        index: (P,) int64 target rows in [0, dim_size).
        dim_size: output rows.
    Returns:
        (dim_size, C); rows that receive nothing are 0.
    """
    out = torch.zeros(dim_size, src.shape[1], dtype=src.dtype, device=src.device)
    return out.scatter_reduce(0, index.unsqueeze(1).expand_as(src), src, reduce="amax", include_self=False)


def scatter_mean(src: torch.Tensor, index: torch.Tensor, dim_size: int) -> torch.Tensor:
    """Mean of the rows of src that share an index (packed data); (dim_size, C), empty rows 0."""
    out = torch.zeros(dim_size, src.shape[1], dtype=src.dtype, device=src.device)
    return out.scatter_reduce(0, index.unsqueeze(1).expand_as(src), src, reduce="mean", include_self=False)


def knn_interpolate(x_sub: torch.Tensor, pos_sub: torch.Tensor, pos: torch.Tensor, k: int = 3,
                    approximate: bool = False, *, window: int = 16, serials: tuple | None = None) -> torch.Tensor:
    """Inverse-squared-distance interpolation of features from a sub-sampled level (as PyG's knn_interpolate).

    Args:
        x_sub: (B, M, C) features at pos_sub.
        pos_sub: (B, M, 3).
        pos: (B, N, 3) where features are wanted.
        k: neighbours used (clamped to M).
        approximate: find the neighbours by serial_knn (with this window) instead of exactly.
        serials: (Serialization of pos, of pos_sub) on one grid for serial_knn, if at hand.
    Returns:
        (B, N, C).
    """
    idx, w = interpolation_weights(pos_sub, pos, k, approximate, window=window, serials=serials)
    return interpolate(x_sub, idx, w)


def interpolation_weights(pos_sub: torch.Tensor, pos: torch.Tensor, k: int = 3, approximate: bool = False, *,
                          window: int = 16, serials: tuple | None = None, kernels=None
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """The neighbours and weights of knn_interpolate (same arguments): idx (B, N, k') into pos_sub and
    inverse-squared-distance weights (B, N, k') summing to 1, k' = min(k, M). They depend on distances only,
    so they hold for every rotation of the points."""
    k = min(k, pos_sub.shape[1])
    if approximate:
        q_ser, r_ser = serials if serials is not None else (None, None)
        idx, d2 = serial_knn(pos, pos_sub, k, window=window, query_serial=q_ser, ref_serial=r_ser, kernels=kernels)
    else:
        idx, d2 = knn(pos, pos_sub, k)
    w = 1.0 / d2.clamp_min(1e-16)
    return idx, w / w.sum(-1, keepdim=True)


def interpolate(x_sub: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """sum_j w_ij x_sub[idx_ij]: (B, N, C) from x_sub (B, M, C), idx and w (B or 1, N, k)."""
    if torch.is_grad_enabled() and x_sub.requires_grad:
        return (index_points(x_sub, idx) * w.unsqueeze(-1)).sum(-2)
    # Column by column: k gathers of (N, C) rows instead of one (N, k, C) tensor (the same sum, to rounding).
    out = None
    for j in range(idx.shape[-1]):
        term = index_points(x_sub, idx[..., j]).mul_(w[..., j:j + 1])
        out = term if out is None else out.add_(term)
    return out


def voxel_grid_sample(points: torch.Tensor, size: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Voxel-grid average of one packed cloud (grid anchored at the min corner, as PyG GridSampling).

    Args:
        points: (P, 3).
        size: voxel edge, same unit as points.
    Returns:
        centres (V, 3) mean position per occupied voxel, and voxel (P,) int64 voxel id of each point.
    """
    q = torch.floor((points - points.amin(0)) / size).to(torch.long)
    _, voxel = torch.unique(q, dim=0, return_inverse=True)
    V = int(voxel.max()) + 1 if len(voxel) else 0
    return scatter_mean(points, voxel, V), voxel


# Magic-number bit spreading ("part 1 by 2"): moves bit b of a 10-bit integer to bit 3 b, in 4 shift-or-mask
# steps instead of a loop over bits (13 tensor ops per axis instead of 40: ~2 ms per forward pass on CPU).
_SPREAD_STEPS = ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249))


def _spread_bits(v: torch.Tensor, bits: int) -> torch.Tensor:
    if bits > 10:  # the masks cover 10 bits; split wider integers into 10-bit pieces
        low = _spread_bits(v & 1023, 10)
        return low | (_spread_bits(v >> 10, bits - 10) << 30)
    for shift, mask in _SPREAD_STEPS:
        v = (v | (v << shift)) & mask
    return v


_SPREAD_TABLES: dict = {}


def _spread_table(device) -> torch.Tensor:
    """The 1024 spread 10-bit values, per device (a gather replaces the 12 shift-or-mask ops)."""
    key = str(device)
    if key not in _SPREAD_TABLES:
        _SPREAD_TABLES[key] = _spread_bits(torch.arange(1024, dtype=torch.long), 10).to(device)
    return _SPREAD_TABLES[key]


def _morton_from_grid(pos: torch.Tensor, lo: torch.Tensor, span: torch.Tensor, bits: int) -> torch.Tensor:
    q = ((pos - lo) / span * (2 ** bits - 1)).round().to(torch.long).clamp(0, 2 ** bits - 1)
    if bits <= 10:
        t = _spread_table(pos.device)
        s = t[q]  # (..., 3) spread coordinates
        return s[..., 0] | (s[..., 1] << 1) | (s[..., 2] << 2)
    return _spread_bits(q[..., 0], bits) | (_spread_bits(q[..., 1], bits) << 1) | (_spread_bits(q[..., 2], bits) << 2)


# Offsets (fractions of the bounding-box span) of the serialization grids used by serial_knn. Non-dyadic,
# so the Z-curve's block boundaries of one grid fall inside blocks of the other.
SERIAL_SHIFTS = (0.0, 1.0 / 3.0)  # exactly two curves

# serial_knn picks its k nearest candidates by k passes of min() up to this k, by topk above (faster each way).
_MIN_LOOP_MAX_K = 4


def _bounding_cube(pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    lo = pos.amin(1, keepdim=True)
    span = (pos.amax(1, keepdim=True) - lo).amax(-1, keepdim=True).clamp_min(1e-9)
    return lo, span


class Serialization:
    """The Z-order serializations of one point set, one per grid of SERIAL_SHIFTS, computed once and shared.

    serial_knn, serial_knn_graph, morton_subsample and knn_interpolate accept these, so the operators of one
    level (its kNN graph, the sub-sampling below it, the pooling and the interpolation back) sort the same
    codes once instead of once each. Results are identical to computing them inside each call, because all
    those calls put the grid on the bounding cube of the level's points (sub-sampled points lie inside it).

    Args:
        pos: (B, N, 3), or None when codes are given.
        grid: (lo (B, 1, 3), span (B, 1, 1)) of the shift-0 grid; default the bounding cube of pos.
        bits: Morton bits per axis.
        codes: the per-curve codes (B, N) int64, when already known (see subset).
    """

    def __init__(self, pos: torch.Tensor | None, grid: tuple | None = None, bits: int = 10, *,
                 codes: list | None = None):
        self.lo, self.span = _bounding_cube(pos) if grid is None else grid
        self.bits = bits
        self.codes = codes if codes is not None else [
            _morton_from_grid(pos, self.lo - s * self.span, self.span * (1.0 + s), bits) for s in SERIAL_SHIFTS]
        self.n = self.codes[0].shape[1]
        self._sorted: list = [None] * len(SERIAL_SHIFTS)
        self._rank: list = [None] * len(SERIAL_SHIFTS)
        self._cross = None

    def sorted(self, curve: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(codes sorted, order) of one curve, (B, N) each; stable."""
        if self._sorted[curve] is None:
            self._sorted[curve] = torch.sort(self.codes[curve], dim=1, stable=True)
        return self._sorted[curve]

    def rank(self, curve: int) -> torch.Tensor:
        """(B, N) place of each point on one curve (the inverse of its order)."""
        if self._rank[curve] is None:
            order = self.sorted(curve)[1]
            rank = torch.empty_like(order)
            rank.scatter_(1, order, torch.arange(self.n, device=order.device).expand_as(order))
            self._rank[curve] = rank
        return self._rank[curve]

    def second_in_first(self) -> torch.Tensor:
        """(B, N) the rank on the first curve of each place of the second curve's order."""
        if self._cross is None:
            self._cross = torch.gather(self.rank(0), 1, self.sorted(1)[1])
        return self._cross

    def subset(self, idx: torch.Tensor) -> Serialization:
        """The serialization of the points idx (B, M) on the same grids (codes gathered, not recomputed)."""
        return Serialization(None, grid=(self.lo, self.span), bits=self.bits,
                             codes=[torch.gather(c, 1, idx) for c in self.codes])


def _grid_for(query: torch.Tensor, ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    lo = torch.minimum(ref.amin(1, keepdim=True), query.amin(1, keepdim=True))
    hi = torch.maximum(ref.amax(1, keepdim=True), query.amax(1, keepdim=True))
    return lo, (hi - lo).amax(-1, keepdim=True).clamp_min(1e-9)


def _windows(t: torch.Tensor, start: torch.Tensor, width: int) -> torch.Tensor:
    """Rows start .. start + width - 1 of each cloud of t (B, N, D): (B, M, width, D), for start (B, M) in
    [0, N - width]. One copy of contiguous blocks (a strided view over the rows, then index_select)."""
    B, N, D = t.shape
    t = t.contiguous()
    blocks = t.as_strided((B * N - width + 1, width * D), (D, 1))  # row s: the rows s .. s + width - 1
    flat = (start + (torch.arange(B, device=t.device) * N).view(B, 1)).reshape(-1)
    return torch.index_select(blocks, 0, flat).view(B, start.shape[1], width, D)


def _nearest_in_windows(query: torch.Tensor, ref_sorted: list, dup: torch.Tensor, starts: list, width: int,
                        k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest of each query's candidates: ``width`` consecutive points of each curve's sorted order
    from ``starts[c]`` (B, M), duplicates (B, M, 2 width) of the second curve excluded. Returns the chosen
    columns j (B, M, k) (column c * width + o: curve c, sorted place starts[c] + o) and their squared distances."""
    B, M, _ = query.shape
    d2 = torch.empty(B, M, len(ref_sorted) * width, dtype=query.dtype, device=query.device)
    for c, (pts, start) in enumerate(zip(ref_sorted, starts)):
        win = _windows(pts, start, width)  # (B, M, width, 3)
        out = d2[..., c * width:(c + 1) * width]
        for a in range(3):  # one coordinate at a time, summed in axis order
            da = (win[..., a] - query[..., a:a + 1]).square_()
            if a == 0:
                out.copy_(da)
            else:
                out.add_(da)
    d2[..., width:].masked_fill_(dup, float("inf"))
    if k <= _MIN_LOOP_MAX_K:
        idx, dist = [], []
        for t in range(k):
            v, j = d2.min(-1, keepdim=True)
            idx.append(j)
            dist.append(v)
            if t + 1 < k:
                d2.scatter_(-1, j, float("inf"))
        return torch.cat(idx, -1), torch.cat(dist, -1)
    d, j = torch.topk(d2, k, dim=-1, largest=False, sorted=True)
    return j, d


def serial_knn(query: torch.Tensor, ref: torch.Tensor, k: int, *, window: int = 16, bits: int = 10,
               query_serial: Serialization | None = None, ref_serial: Serialization | None = None,
               kernels=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Approximate kNN through space-filling-curve serialization (the idea behind PTv3's serialized neighbours).

    The reference points are sorted along Z-order curves of two shifted grids; each query takes the
    ``window`` reference points on either side of its place on each curve as candidates (4 * window at most,
    duplicates removed) and keeps the k nearest of them exactly. Cost O((N + M) log N + M * window) instead
    of O(M * N). Deterministic. Recall against exact kNN is typically > 0.9 for k = 16 on surface clouds
    (tested); a point's own copy in ref is always found.

    Args:
        query: (B, M, 3).
        ref: (B, N, 3), N >= k.
        k: neighbours.
        window: candidates taken on either side, per curve.
        bits: Morton bits per axis.
        query_serial, ref_serial: precomputed serializations of query and ref on one common grid (both or
            neither; see Serialization). Default: computed here on the bounding cube of query and ref.
        kernels: the native kernels' module (systems/native) for the candidate search: the same neighbours
            (ties aside) without the (B, M, 4 window) distance tensors.
    Returns:
        idx (B, M, k) int64 nearest first, dist2 (B, M, k).
    """
    B, M, _ = query.shape
    N = ref.shape[1]
    if k > N:
        raise ValueError(f"serial_knn: k = {k} > {N} reference points")
    if N <= 2 * window:
        return knn(query, ref, k)
    if (query_serial is None) != (ref_serial is None):
        raise ValueError("serial_knn: pass both serializations or neither")
    if ref_serial is None:
        ref_serial = Serialization(ref, grid=_grid_for(query, ref), bits=bits)
        query_serial = ref_serial if query is ref else Serialization(query, grid=(ref_serial.lo, ref_serial.span),
                                                                     bits=bits)
    if ref_serial.n != N or query_serial.n != M:
        raise ValueError("serial_knn: a serialization does not match its points")
    width = 2 * window
    starts, ref_sorted = [], []
    for curve in range(len(SERIAL_SHIFTS)):
        sorted_r, order_r = ref_serial.sorted(curve)
        place = torch.searchsorted(sorted_r, query_serial.codes[curve])  # (B, M)
        starts.append((place - window).clamp(0, N - width))
        ref_sorted.append(index_points(ref, order_r))  # (B, N, 3) in the curve's order
    if kernels is not None:
        # The batch as one flat cloud: each cloud's places, points and starts offset by its first row.
        off = (torch.arange(B, device=query.device) * N).view(B, 1)
        flat = lambda t: (t + off).reshape(-1)  # noqa: E731
        idx, d = kernels.serial_window_knn(
            query.reshape(B * M, 3).contiguous(), ref_sorted[0].reshape(B * N, 3).t().contiguous(),
            ref_sorted[1].reshape(B * N, 3).t().contiguous(),
            flat(ref_serial.sorted(0)[1]), flat(ref_serial.sorted(1)[1]), flat(ref_serial.second_in_first()),
            flat(starts[0]), flat(starts[1]), width, k)
        return idx.view(B, M, k) - off.unsqueeze(-1), d.view(B, M, k)
    # A candidate of the second curve is a duplicate when its rank on the first curve lies in the query's
    # first window.
    r = _windows(ref_serial.second_in_first().unsqueeze(-1), starts[1], width)[..., 0]
    r = r - starts[0].unsqueeze(-1)
    j, d = _nearest_in_windows(query, ref_sorted, (r >= 0) & (r < width), starts, width, k)
    # Back from (curve, place in its order) to point indices, for the k chosen only.
    first = j < width
    place = torch.where(first, starts[0].unsqueeze(-1) + j, starts[1].unsqueeze(-1) + j - width).reshape(B, -1)
    idx = torch.where(first, torch.gather(ref_serial.sorted(0)[1], 1, place).view(B, M, k),
                      torch.gather(ref_serial.sorted(1)[1], 1, place).view(B, M, k))
    return idx, d


def serial_knn_graph(pos: torch.Tensor, k: int, *, window: int = 16, serial: Serialization | None = None,
                     kernels=None) -> torch.Tensor:
    """Approximate kNN graph with self loop first: (B, N, k + 1) int64 (see serial_knn)."""
    N = pos.shape[1]
    if N <= 2 * window:
        return knn_graph(pos, k)
    idx, _ = serial_knn(pos, pos, min(k + 1, N), window=window, query_serial=serial, ref_serial=serial,
                        kernels=kernels)
    self_idx = torch.arange(N, device=pos.device).view(1, N, 1).expand(pos.shape[0], N, 1)
    is_self = idx == self_idx
    if bool(is_self[..., 0].all()):  # nearest first: the point itself (distance 0) leads unless it has twins
        return idx
    order = torch.argsort(is_self.to(torch.int8), dim=-1, descending=True, stable=True)
    idx = torch.gather(idx, -1, order)  # the point itself (always a candidate at distance 0) first
    return torch.cat([self_idx, idx[..., 1:]], -1)
