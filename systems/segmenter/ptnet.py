"""``PointTransformerNet`` ("ptnet"), our default segmentation network (what it is: networks.py).

Its forward pass is two steps:

- ``structure(pos)``: everything that depends only on where the points are: the sub-sampling, each level's
  kNN graph, the pooling neighbourhoods and the interpolation neighbours and weights (a ``Structure`` of
  index and weight tensors); a third of the time of a forward pass on CPU;
- ``apply(pos, structure)``: the learned layers on those neighbourhoods.

``forward(pos) = apply(pos, structure(pos))``. Test-time views (rotations of one cloud about its centroid,
tta.py) keep every distance, so ``forward_views(shared=True)`` can compute the structure once, on the first
view (the cloud itself), and apply the layers to every view with it. View 0 is then forward(cloud) itself; a
rotated view differs from forward(rotated view) only in which points the Z-order sub-sampling and approximate
kNN pick (they follow the axes): the views see one set of neighbourhoods, each in its own orientation. That
costs accuracy: the views' own sub-samplings are part of what the averaging gains (``ptnet_wide.pt`` on the
72 rodlet test clouds, 8 views: any-identity success 87.5 % / target mIoU 0.775 shared, 92.4 % / 0.816 each
view its own), so the Segmenter shares only when told to (SegmenterConfig.tta_shared).

Without autograd (inference) the max-pooling and the interpolation gather one neighbour column at a time
(maximum / weighted sum of (N, C) rows instead of one (N, k, C) tensor): the same values (the max exactly,
the sums to rounding) with less memory traffic; with autograd (training) they run as written in the formulas.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lapclip.systems.segmenter import ops


def _norm_relu(norm: nn.LayerNorm, y: torch.Tensor, residual: torch.Tensor | None = None, kernels=None):
    """relu(residual + norm(y)) (relu(norm(y)) without a residual). With the native kernels (inference) in one
    pass, written into y: callers pass a y of their own making (a layer's fresh output)."""
    if kernels is None or (torch.is_grad_enabled() and y.requires_grad):
        return torch.relu(norm(y) if residual is None else residual + norm(y))
    C = y.shape[-1]
    flat = y.reshape(-1, C)
    flat = flat if flat.is_contiguous() else flat.contiguous()
    res = torch.empty(0) if residual is None else residual.reshape(-1, C).contiguous()
    return kernels.layer_norm_relu_(flat, norm.weight, norm.bias, res, norm.eps).view(y.shape)


class _LinLN(nn.Module):
    """Linear -> LayerNorm -> ReLU (per point; no batch statistics)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.lin = nn.Linear(c_in, c_out, bias=False)
        self.norm = nn.LayerNorm(c_out)

    def forward(self, x, kernels=None):
        return _norm_relu(self.norm, self.lin(x), kernels=kernels)


class _Graph:
    """One level's neighbourhoods: points (B, N, 3) in normalized units, nbr (B or 1, N, K) with the point itself
    first, the level's scale (normalized units per relative-position unit) and the native kernels to use (or
    None). ``rel`` (B, N, K, 3), the scaled relative positions, is made on first use (the full-resolution level
    never needs it)."""

    def __init__(self, pos: torch.Tensor, nbr: torch.Tensor, scale: float, kernels=None):
        self.pos, self.nbr, self.scale, self.kernels = pos, nbr, scale, kernels
        self._rel = None

    @property
    def rel(self) -> torch.Tensor:
        if self._rel is None:
            self._rel = (ops.index_points(self.pos, self.nbr) - self.pos.unsqueeze(2)) / self.scale
        return self._rel


def _flat_rows(nbr: torch.Tensor, B: int, N: int) -> torch.Tensor:
    """Neighbour indices (B or 1, M, K) into each cloud's N rows as (B M, K) indices into the batch's B N rows."""
    if B == 1:
        return nbr.reshape(-1, nbr.shape[-1]).contiguous()
    off = (torch.arange(B, device=nbr.device) * N).view(B, 1, 1)
    return (nbr.expand(B, -1, -1) + off).reshape(-1, nbr.shape[-1])


def _gather_max(y: torch.Tensor, nbr: torch.Tensor, kernels=None) -> torch.Tensor:
    """index_points(y, nbr).amax(2): (B, M, C), the max over each row's neighbours (nbr (B or 1, M, K))."""
    if torch.is_grad_enabled() and y.requires_grad:
        return ops.index_points(y, nbr).amax(2)
    if kernels is not None:
        B, N, C = y.shape
        return kernels.gather_max(y.reshape(B * N, C).contiguous(), _flat_rows(nbr, B, N)).view(B, nbr.shape[1], C)
    out = ops.index_points(y, nbr[..., 0])
    for j in range(1, nbr.shape[-1]):
        torch.maximum(out, ops.index_points(y, nbr[..., j]), out=out)
    return out


def _max_pool_linear(lin_x: nn.Linear, lin_rel: nn.Linear, x, pos, nbr, centres, scale: float, kernels=None):
    """max_j (lin_x(x_j) + lin_rel((p_j - p_i) / scale)) over each centre i's neighbours j, computed as
    max_j (lin_x(x_j) + W p_j / s) - W p_i / s + b: exact (lin_rel is affine and the max commutes with a
    per-centre shift) and it gathers one tensor instead of building relative positions for every pair.

    centres: (B or 1, M) indices into pos of the centres i, or None when every point is its own centre.
    """
    p = nn.functional.linear(pos, lin_rel.weight / scale)
    p_i = p if centres is None else ops.index_points(p, centres)
    if torch.is_grad_enabled():
        return _gather_max(lin_x(x) + p, nbr, kernels) - p_i + lin_rel.bias
    # Inference: the same operations in place on the layer's own temporaries.
    return _gather_max(lin_x(x).add_(p), nbr, kernels).sub_(p_i).add_(lin_rel.bias)


class _VectorAttention(nn.Module):
    """PT-v1 vector attention on a kNN neighbourhood (B, N, K) with grouped weights (PTv2):
    out_i = sum_j softmax_j(w_ij) * (v_j + delta_ij), w_ij = attn(q_i - k_j + delta_ij),
    delta_ij = pos_nn(rel_ij) = W2 h_ij + b2, h_ij = relu(W1 rel_ij + b1).

    Computed without forming delta for every pair (the same function, reordered by linearity):
    - attn's first layer A (C -> G) goes inside: A (q_i - k_j + delta_ij) = A q_i - A k_j + (A W2) h_ij + A b2,
      so only G-wide keys are gathered;
    - the delta part of the output of group g is sum_j w_ijg (W2 h_ij + b2)_g = W2_g (sum_j w_ijg h_ij) + b2_g
      (the weights of a group sum to 1 over j): one small batched matmul instead of W2 on all N K pairs.
    """

    def __init__(self, c: int, groups: int = 8):
        super().__init__()
        self.c, self.groups = c, groups
        self.qkv = nn.Linear(c, 3 * c)  # fused q, k, v
        self.pos_nn = nn.Sequential(nn.Linear(3, c), nn.ReLU(), nn.Linear(c, c))
        self.attn_nn = nn.Sequential(nn.Linear(c, groups), nn.ReLU(), nn.Linear(groups, groups))

    def forward(self, x, g: _Graph):
        G, C = self.groups, self.c
        if g.kernels is not None and not (torch.is_grad_enabled() and x.requires_grad):
            B, N, _ = x.shape
            return self._fused(g.kernels, x.reshape(B * N, C), g.pos.reshape(B * N, 3), _flat_rows(g.nbr, B, N),
                               g.scale).view(B, N, C)
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        lin_a, lin_p1, lin_p2 = self.attn_nn[0], self.pos_nn[0], self.pos_nn[2]
        h = torch.relu(lin_p1(g.rel))  # (B, N, K, C)
        a = nn.functional.linear(h, lin_a.weight @ lin_p2.weight, lin_a.weight @ lin_p2.bias + lin_a.bias)
        a = a + nn.functional.linear(q, lin_a.weight).unsqueeze(2)
        a = a - ops.index_points(nn.functional.linear(k, lin_a.weight), g.nbr)
        w = torch.softmax(self.attn_nn[2](torch.relu(a)), dim=2)  # (B, N, K, G)
        B, N, K, _ = h.shape
        w_t = w.transpose(2, 3)  # (B, N, G, K)
        # sum_j w_ijg v_j for all groups and channels by one batched matmul, then each group's own channels
        # (G times the products, but a matmul beats the broadcast multiply and sum over K on CPU).
        vw = torch.matmul(w_t, ops.index_points(v, g.nbr)).view(B, N, G, G, C // G)
        out_v = torch.diagonal(vw, dim1=2, dim2=3).transpose(-1, -2)  # (B, N, G, C/G)
        hw = torch.matmul(w_t, h)  # (B, N, G, C): sum_j w_ijg h_ij
        out_d = torch.einsum("bngc,gdc->bngd", hw, lin_p2.weight.view(G, C // G, C))
        return (out_v + out_d + lin_p2.bias.view(G, C // G)).reshape(B, N, C)

    def _folded(self, scale: float) -> dict:
        """The native path's weight products (a few small matrix products, made at every forward pass: a cache
        would need to know of every change to the weights, and fused optimizers leave no trace of theirs). q
        and k enter the attention only through A = attn_nn[0]'s weight, so one linear layer
        [A W_q; A W_k; W_v] gives A q, A k and v: 2 G + C outputs where qkv and the two products by A take
        3 C + 2 G."""
        lin_a, lin_p1, lin_p2, lin_a2 = self.attn_nn[0], self.pos_nn[0], self.pos_nn[2], self.attn_nn[2]
        G, C = self.groups, self.c
        W_q, W_k, W_v = self.qkv.weight.chunk(3, dim=0)
        b_q, b_k, b_v = self.qkv.bias.chunk(3)
        A = lin_a.weight
        return {"weight": torch.cat([A @ W_q, A @ W_k, W_v]), "bias": torch.cat([A @ b_q, A @ b_k, b_v]),
                "W1": lin_p1.weight / scale, "b1": lin_p1.bias.contiguous(),
                "Mt": (A @ lin_p2.weight).t().contiguous(), "cst": (A @ lin_p2.bias + lin_a.bias).contiguous(),
                "A2t": lin_a2.weight.t().contiguous(), "bA2": lin_a2.bias.contiguous(),
                "W2t": lin_p2.weight.view(G, C // G, C).transpose(1, 2).contiguous(), "b2": lin_p2.bias.contiguous()}

    def _fused(self, kernels, x, pos, nbr, scale: float):
        """forward by the native kernel on flat rows (x (R, C), pos (R, 3), nbr (R, K) into the rows): the same
        function, with A q, A k and v from one folded linear layer (:meth:`_folded`), lin_p1's product moved onto
        the points (W1 (p_j - p_i) / s = P_j - P_i, P = W1 p / s) and no (R, K, C) tensor."""
        f = self._folded(scale)
        G = self.groups
        qkv = nn.functional.linear(x, f["weight"], f["bias"])
        P = nn.functional.linear(pos, f["W1"])
        return kernels.vector_attention(
            P, qkv[:, 2 * G:].contiguous(), qkv[:, :G].contiguous(), qkv[:, G:2 * G].contiguous(),
            nbr.contiguous(), f["b1"], f["Mt"], f["cst"], f["A2t"], f["bA2"], f["W2t"], f["b2"])


class _ResBlock(nn.Module):
    """Residual Point Transformer block: relu(x + LN(Linear(relu(LN(attn(relu(LN(Linear(x))))))))."""

    def __init__(self, c: int, groups: int = 8):
        super().__init__()
        self.pre = _LinLN(c, c)
        self.attn = _VectorAttention(c, groups)
        self.norm_attn = nn.LayerNorm(c)
        self.post = nn.Linear(c, c, bias=False)
        self.norm_post = nn.LayerNorm(c)

    def forward(self, x, g: _Graph):
        y = _norm_relu(self.norm_attn, self.attn(self.pre(x, g.kernels), g), kernels=g.kernels)
        return _norm_relu(self.norm_post, self.post(y), x, g.kernels)


class _LocalBlock(nn.Module):
    """Cheap residual local aggregation for the full-resolution level:
    relu(x + LN(max_j (W_x x_j + W_r rel_ij))) (see _max_pool_linear for how it is computed)."""

    def __init__(self, c: int):
        super().__init__()
        self.lin_x = nn.Linear(c, c, bias=False)
        self.lin_rel = nn.Linear(3, c)
        self.norm = nn.LayerNorm(c)

    def forward(self, x, g: _Graph):
        y = _max_pool_linear(self.lin_x, self.lin_rel, x, g.pos, g.nbr, None, g.scale, g.kernels)
        return _norm_relu(self.norm, y, x, g.kernels)


class _Down(nn.Module):
    """Sub-sample, then max-pool W [relative xyz, features] over each centre's k neighbours, LN, ReLU."""

    def __init__(self, c_in: int, c_out: int, k: int, sampler: str, scale: float, ratio: float = 0.25):
        super().__init__()
        self.k, self.sampler, self.scale, self.ratio = k, sampler, scale, ratio
        self.lin_x = nn.Linear(c_in, c_out, bias=False)
        self.lin_rel = nn.Linear(3, c_out)
        self.norm = nn.LayerNorm(c_out)

    def neighbours(self, pos, serial: ops.Serialization | None = None, kernels=None):
        """The centres (B, M) sub-sampled from pos, each centre's k neighbours (B, M, k) in pos, and the centres'
        Serialization on pos's grid (None when serial, pos's own, is None: exact kNN)."""
        m = ops.subsample_count(pos.shape[1], self.ratio)
        if self.sampler == "morton":
            centres = ops.morton_subsample(pos, m, serial)
        else:
            centres = ops.farthest_point_sample(pos, m)
        pos_sub = ops.index_points(pos, centres)
        k = min(self.k, pos.shape[1])
        if serial is None:
            return centres, ops.knn(pos_sub, pos, k)[0], None
        sub_serial = serial.subset(centres)
        nbr = ops.serial_knn(pos_sub, pos, k, query_serial=sub_serial, ref_serial=serial, kernels=kernels)[0]
        return centres, nbr, sub_serial

    def pool(self, x, pos, centres, nbr, kernels=None):
        """Features (B, M, c_out) of the centres from x (B, N, c_in) at pos (B, N, 3)."""
        y = _max_pool_linear(self.lin_x, self.lin_rel, x, pos, nbr, centres, self.scale, kernels)
        return _norm_relu(self.norm, y, kernels=kernels)

    def forward(self, x, pos, serial: ops.Serialization | None = None):
        """Returns (features, sub-sampled positions, the sub-sampled points' Serialization on pos's grid or None)."""
        centres, nbr, sub_serial = self.neighbours(pos, serial)
        return self.pool(x, pos, centres, nbr), ops.index_points(pos, centres), sub_serial


class _Up(nn.Module):
    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.mlp_sub = _LinLN(c_in, c_out)
        self.mlp = _LinLN(c_out, c_out)

    def forward(self, x, x_sub, idx, w, kernels=None):
        """x (B, N, c_out) plus x_sub (B, M, c_in) interpolated by (idx, w) (ops.interpolation_weights)."""
        return self.mlp(x, kernels) + ops.interpolate(self.mlp_sub(x_sub, kernels), idx, w)


@dataclass
class Structure:
    """The point-position side of one forward pass (batch B, or 1 shared by test-time views).

    nbrs: per level l = 0..3, (B, N_l, k_l + 1) its kNN graph, the point itself first.
    centres: per stage i = 0..2, (B, N_{i+1}) the points of level i kept for level i + 1.
    pools: per stage i, (B, N_{i+1}, 16) each centre's neighbours in level i.
    interp: per stage i, (idx (B, N_i, 3) into level i + 1, weights (B, N_i, 3)) of the interpolation back.
    """

    nbrs: list
    centres: list
    pools: list
    interp: list


class PointTransformerNet(nn.Module):
    """Our default segmentation network. (B, N, 3) metres -> (B, N, num_classes). See networks.py.

    Args:
        num_classes: output classes.
        widths: channels per level (full resolution first).
        ks: neighbours of the attention at each level.
        input_scale_m: metres per normalized unit (fixed, not per cloud).
        approx_above: levels with more points than this use serialized approximate kNN.
    """

    arch = "ptnet"
    min_points = 64
    # Inference on float32 CPU clouds (one or a batch) by the native kernels where they are built
    # (systems/native); False: torch's operators always (SegmenterConfig.native_kernels).
    use_native = True

    def __init__(self, num_classes: int = 7, widths=(32, 64, 128, 256), ks=(8, 8, 16, 16),
                 input_scale_m: float = 0.1, approx_above: int = 600):
        super().__init__()
        w = list(widths)
        self.ks, self.input_scale_m, self.approx_above = tuple(ks), input_scale_m, approx_above
        self.mlp_input = _LinLN(3, w[0])
        self.transformer_input = _LocalBlock(w[0])
        # Level spacing grows ~2x per level (ratio 0.25 on a surface); relative xyz scaled to ~1.
        self.transition_down = nn.ModuleList([
            _Down(w[i], w[i + 1], 16, "morton", scale=0.1 * 2 ** i) for i in range(3)])
        self.transformers_down = nn.ModuleList([_ResBlock(w[i + 1]) for i in range(3)])
        self.transformer_summit = _ResBlock(w[3])
        self.transition_up = nn.ModuleList([_Up(w[i + 1], w[i]) for i in range(3)])
        self.transformers_up = nn.ModuleList([_LocalBlock(w[0])] + [_ResBlock(w[i]) for i in (1, 2)])
        self.mlp_output = nn.Sequential(nn.Linear(w[0], w[0]), nn.ReLU(), nn.Linear(w[0], num_classes))

    def normalize(self, pos: torch.Tensor) -> torch.Tensor:
        """Metres -> normalized units: centred on each cloud's centroid, divided by input_scale_m."""
        return (pos - pos.mean(1, keepdim=True)) / self.input_scale_m

    def _serialize(self, pos):
        # Levels with many points share one serialization between their graph, pooling and interpolation.
        return ops.Serialization(pos) if pos.shape[1] > self.approx_above else None

    def _graph_nbr(self, pos, level, serial, kernels=None):
        k = min(self.ks[level], pos.shape[1] - 1)
        if serial is not None:
            return ops.serial_knn_graph(pos, k, window=8 if k <= 8 else 16, serial=serial, kernels=kernels)
        return ops.knn_graph(pos, k)

    def kernels(self, pos: torch.Tensor):
        """The native kernels' module for this pass, or None: only for inference (no autograd) on float32 CPU
        clouds, where use_native and they are built."""
        if not self.use_native or torch.is_grad_enabled() or pos.device.type != "cpu" or pos.dtype != torch.float32:
            return None
        from lapclip.systems.native import kernels

        return kernels()

    def structure(self, pos: torch.Tensor) -> Structure:
        """The Structure of normalized positions pos (B, N, 3) (see the module docstring)."""
        kern = self.kernels(pos)
        ser = self._serialize(pos)
        s = Structure([self._graph_nbr(pos, 0, ser, kern)], [], [], [])
        for i, down in enumerate(self.transition_down):
            centres, nbr, sub_ser = down.neighbours(pos, ser, kern)
            pos_sub = ops.index_points(pos, centres)
            s.interp.append(ops.interpolation_weights(pos_sub, pos, 3, approximate=ser is not None,
                                                      serials=None if ser is None else (ser, sub_ser),
                                                      kernels=kern))
            pos, ser = pos_sub, self._serialize(pos_sub)
            s.nbrs.append(self._graph_nbr(pos, i + 1, ser, kern))
            s.centres.append(centres)
            s.pools.append(nbr)
        return s

    def apply(self, pos: torch.Tensor, s: Structure) -> torch.Tensor:
        """Logits (B, N, num_classes) of normalized positions pos (B, N, 3) on the Structure s (batch B or 1)."""
        kern = self.kernels(pos)
        x = self.mlp_input(pos, kern)
        g = _Graph(pos, s.nbrs[0], 0.1, kern)
        x = self.transformer_input(x, g)
        xs, gs = [x], [g]
        for i, (down, block) in enumerate(zip(self.transition_down, self.transformers_down)):
            x = down.pool(x, pos, s.centres[i], s.pools[i], kern)
            pos = ops.index_points(pos, s.centres[i])
            g = _Graph(pos, s.nbrs[i + 1], 0.1 * 2 ** (i + 1), kern)
            x = block(x, g)
            xs.append(x)
            gs.append(g)
        x = self.transformer_summit(x, gs[-1])
        for i in (2, 1, 0):
            x = self.transition_up[i](xs[i], x, *s.interp[i], kern)
            x = self.transformers_up[i](x, gs[i])
        return self.mlp_output(x)

    def forward(self, pos: torch.Tensor) -> torch.Tensor:
        pos = self.normalize(pos)
        return self.apply(pos, self.structure(pos))

    def forward_views(self, views: torch.Tensor, shared: bool = False, chunk: int | None = None) -> torch.Tensor:
        """Logits (V, N, num_classes) of V test-time views (V, N, 3) of one cloud (views[0] the cloud itself,
        the others rotations of it about its centroid), ``chunk`` views per pass (<= 0: all in one; None: all
        in one where the native kernels run, else one at a time).

        shared: every view on the structure of views[0] (computed once); False: each view its own, as
        forward(views) (the same logits whatever the chunk). On torch's operators one view per pass keeps the
        neighbourhood tensors in cache (a batch of 8 took 1.5-2x longer than 8 single passes); the native
        kernels have no such tensors, and one batch of 8 views of 4,650 points took 144-152 ms where 8 single
        passes took 232-241 ms (the linear layers on 8x the rows).
        """
        if chunk is None:
            chunk = 0 if self.kernels(views[:1]) is not None else 1
        step = chunk if chunk > 0 else len(views)
        if not shared:
            return torch.cat([self(views[i:i + step]) for i in range(0, len(views), step)])
        pos = self.normalize(views)
        s = self.structure(pos[:1])
        return torch.cat([self.apply(pos[i:i + step], s) for i in range(0, len(pos), step)])
