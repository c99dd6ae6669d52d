"""Point Transformer segmentation networks in plain torch.

Both networks map positions (B, N, 3) float32 (metres, camera frame C; padded fixed-N batches, see ops.py)
to logits (B, N, num_classes). Each normalizes its input itself, so callers always pass metric points.

- ``ReferencePointTransformer`` ("reference"): the seed paper's network as the reference code builds it
  (docs/reference/seed-code.md "The network"): widths 32-64-128-256, k = 16, 3 down / 3 up stages (ratio 0.25),
  PyG-style PointTransformerConv with mean aggregation over 16 neighbours + self loop, no residuals, BatchNorm in
  the input MLP / TransitionDown / TransitionUp, a constant-1 input feature and per-cloud L-infinity
  scaling. 1,239,815 parameters for 7 classes. Deliberate fixes (docs/reference/seed-code.md "Headline bugs" item 6,
  "The network"): farthest-point sampling has a deterministic start (the reference used a random start), and
  its BatchNorm layers normalize with the statistics of the clouds at hand in eval mode too (running statistics are
  kept, not used; eval mode still updates nothing and is deterministic). The constant-1 input makes the
  features nearly constant over a cloud: measured after 3 epochs, the running variances are 1e-11 to 1e-6,
  far below eps = 1e-5, so the signal lives in the last digits, and the lag of the running means wipes it
  out (eval-mode accuracy 7 %, every point one class; with the cloud's own statistics 94 %). The paper's
  robot experiments ran the network in train mode for the same reason (docs/reference/seed-code.md "Headline bugs"
  item 6).
- ``PointTransformerNet`` ("ptnet", our default): residual PT-v1-style blocks with LayerNorm (works on a
  single cloud at inference, no batch statistics), metric input (centred on the centroid, divided by a
  fixed 0.1 m), geometric input features (the normalized xyz), relative-xyz features in TransitionDown,
  deterministic sub-sampling (an even stride along the Z-order curve, at every level), serialized (Z-order)
  approximate kNN at the large levels, k = 8 at full resolution, fused q/k/v projections.
  Its forward pass is written for speed without changing the function (tested against the formulas written
  out pair by pair): affine position terms are taken out of the max-pooling, the attention's first layer is
  applied before gathering, the positional encoding's second layer after the weighted sum, and each level
  sorts its Z-order codes once for its graph, its pooling and the interpolation back to it.

Attribute names shared by both (used by fine-tuning): ``transition_up``, ``transformers_up`` (3 each,
index 0 = finest) and ``mlp_output`` (the head).
"""

from __future__ import annotations

import torch
from torch import nn

from lapclip.systems.segmenter import ops

# --------------------------------------------------------------------------------------------------
# Reference network
# --------------------------------------------------------------------------------------------------

class _BNReLU(nn.Module):
    """Linear -> BatchNorm over all points of the batch -> ReLU (PyG MLP with plain_last=False).

    batch_stats_always: normalize with the batch's statistics in eval mode too (the running statistics are
    kept, as in training, but not used); why the reference needs it: see the module docstring.
    """

    def __init__(self, c_in: int, c_out: int, batch_stats_always: bool = True):
        super().__init__()
        self.lin = nn.Linear(c_in, c_out)
        self.bn = nn.BatchNorm1d(c_out, eps=1e-5, momentum=0.1)
        self.batch_stats_always = batch_stats_always

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, C)
        y = self.lin(x)
        B, N, C = y.shape
        y = y.reshape(B * N, C)
        if self.batch_stats_always and not self.training:
            y = nn.functional.batch_norm(y, None, None, self.bn.weight, self.bn.bias, True, 0.0, self.bn.eps)
        else:
            y = self.bn(y)
        return torch.relu(y.reshape(B, N, C))


class _RefConv(nn.Module):
    """PyG PointTransformerConv (mean aggregation, self loop included in the neighbourhood)."""

    def __init__(self, c: int):
        super().__init__()
        self.lin = nn.Linear(c, c, bias=False)
        self.lin_src = nn.Linear(c, c, bias=False)
        self.lin_dst = nn.Linear(c, c, bias=False)
        # pos_nn = MLP([3, 64, c], norm=None, plain_last=False); attn_nn = MLP([c, 64, c], ...): end in ReLU.
        self.pos_nn = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, c), nn.ReLU())
        self.attn_nn = nn.Sequential(nn.Linear(c, 64), nn.ReLU(), nn.Linear(64, c), nn.ReLU())

    def forward(self, x, pos, nbr):  # x (B,N,C), pos (B,N,3), nbr (B,N,K) incl. self
        delta = self.pos_nn(pos.unsqueeze(2) - ops.index_points(pos, nbr))  # (B,N,K,C)
        a_dst = self.lin_dst(x).unsqueeze(2)
        a_src = ops.index_points(self.lin_src(x), nbr)
        alpha = torch.softmax(self.attn_nn(a_dst - a_src + delta), dim=2)
        msg = ops.index_points(self.lin(x), nbr) + delta
        return (alpha * msg).mean(2)


class _RefBlock(nn.Module):
    """TransformerBlock: relu(lin_in) -> conv -> relu(lin_out); 5c^2 + 196c + 320 parameters."""

    def __init__(self, c: int):
        super().__init__()
        self.lin_in = nn.Linear(c, c)
        self.lin_out = nn.Linear(c, c)
        self.conv = _RefConv(c)

    def forward(self, x, pos, nbr):
        return torch.relu(self.lin_out(self.conv(torch.relu(self.lin_in(x)), pos, nbr)))


class _RefDown(nn.Module):
    def __init__(self, c_in: int, c_out: int, ratio: float = 0.25, k: int = 16):
        super().__init__()
        self.ratio, self.k = ratio, k
        self.mlp = _BNReLU(c_in, c_out)

    def forward(self, x, pos):
        m = ops.subsample_count(pos.shape[1], self.ratio)
        centres = ops.farthest_point_sample(pos, m)
        pos_sub = ops.index_points(pos, centres)
        nbr, _ = ops.knn(pos_sub, pos, min(self.k, pos.shape[1]))
        x = ops.index_points(self.mlp(x), nbr).amax(2)
        return x, pos_sub


class _RefUp(nn.Module):
    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.mlp_sub = _BNReLU(c_in, c_out)
        self.mlp = _BNReLU(c_out, c_out)

    def forward(self, x, x_sub, pos, pos_sub):
        return self.mlp(x) + ops.knn_interpolate(self.mlp_sub(x_sub), pos_sub, pos, k=3)


class ReferencePointTransformer(nn.Module):
    """The reference (kirurc) segmentation Point Transformer. (B, N, 3) metres -> (B, N, num_classes)."""

    arch = "reference"
    min_points = 64  # 3 sub-samplings by 0.25 leave >= 1 point, k = 16 needs a few more

    def __init__(self, num_classes: int = 7, widths=(32, 64, 128, 256), k: int = 16):
        super().__init__()
        self.k = k
        w = list(widths)
        self.mlp_input = _BNReLU(1, w[0])
        self.transformer_input = _RefBlock(w[0])
        self.transition_down = nn.ModuleList([_RefDown(w[i], w[i + 1], 0.25, k) for i in range(3)])
        self.transformers_down = nn.ModuleList([_RefBlock(w[i + 1]) for i in range(3)])
        self.mlp_summit = nn.Sequential(nn.Linear(w[3], w[3]), nn.ReLU())
        self.transformer_summit = _RefBlock(w[3])
        self.transition_up = nn.ModuleList([_RefUp(w[i + 1], w[i]) for i in range(3)])
        self.transformers_up = nn.ModuleList([_RefBlock(w[i]) for i in range(3)])
        self.mlp_output = nn.Sequential(nn.Linear(w[0], 64), nn.ReLU(), nn.Linear(64, num_classes))

    @staticmethod
    def normalize(pos: torch.Tensor) -> torch.Tensor:
        """Per-cloud L-infinity scaling around the point mean (PyG NormalizeScale)."""
        pos = pos - pos.mean(1, keepdim=True)
        return pos * (0.999999 / pos.abs().amax(dim=(1, 2), keepdim=True).clamp_min(1e-12))

    def forward(self, pos: torch.Tensor) -> torch.Tensor:
        pos = self.normalize(pos)
        x = self.mlp_input(torch.ones_like(pos[..., :1]))
        nbr = ops.knn_graph(pos, self.k)
        x = self.transformer_input(x, pos, nbr)
        xs, ps, nbrs = [x], [pos], [nbr]
        for down, block in zip(self.transition_down, self.transformers_down):
            x, pos = down(x, pos)
            nbr = ops.knn_graph(pos, self.k)
            x = block(x, pos, nbr)
            xs.append(x); ps.append(pos); nbrs.append(nbr)
        x = self.transformer_summit(self.mlp_summit(x), pos, nbrs[-1])
        for i in (2, 1, 0):
            x = self.transition_up[i](xs[i], x, ps[i], ps[i + 1])
            x = self.transformers_up[i](x, ps[i], nbrs[i])  # same graph as recomputing it
        return self.mlp_output(x)


# --------------------------------------------------------------------------------------------------
# Our network
# --------------------------------------------------------------------------------------------------

class _LinLN(nn.Module):
    """Linear -> LayerNorm -> ReLU (per point; no batch statistics)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.lin = nn.Linear(c_in, c_out, bias=False)
        self.norm = nn.LayerNorm(c_out)

    def forward(self, x):
        return torch.relu(self.norm(self.lin(x)))


class _Graph:
    """One level's neighbourhoods: points (B, N, 3) in normalized units, nbr (B, N, K) with the point itself
    first, and the level's scale (normalized units per relative-position unit). ``rel`` (B, N, K, 3), the
    scaled relative positions, is made on first use (the full-resolution level never needs it)."""

    def __init__(self, pos: torch.Tensor, nbr: torch.Tensor, scale: float):
        self.pos, self.nbr, self.scale = pos, nbr, scale
        self._rel = None

    @property
    def rel(self) -> torch.Tensor:
        if self._rel is None:
            self._rel = (ops.index_points(self.pos, self.nbr) - self.pos.unsqueeze(2)) / self.scale
        return self._rel


def _max_pool_linear(lin_x: nn.Linear, lin_rel: nn.Linear, x, pos, nbr, centres, scale: float):
    """max_j (lin_x(x_j) + lin_rel((p_j - p_i) / scale)) over each centre i's neighbours j, computed as
    max_j (lin_x(x_j) + W p_j / s) - W p_i / s + b: exact (lin_rel is affine and the max commutes with a
    per-centre shift) and it gathers one tensor instead of building relative positions for every pair.

    centres: (B, M) indices into pos of the centres i, or None when every point is its own centre.
    """
    p = nn.functional.linear(pos, lin_rel.weight / scale)
    y = ops.index_points(lin_x(x) + p, nbr).amax(2)
    p_i = p if centres is None else ops.index_points(p, centres)
    return y - p_i + lin_rel.bias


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
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        lin_a, lin_p1, lin_p2 = self.attn_nn[0], self.pos_nn[0], self.pos_nn[2]
        G, C = self.groups, self.c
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
        y = torch.relu(self.norm_attn(self.attn(self.pre(x), g)))
        return torch.relu(x + self.norm_post(self.post(y)))


class _LocalBlock(nn.Module):
    """Cheap residual local aggregation for the full-resolution level:
    relu(x + LN(max_j (W_x x_j + W_r rel_ij))) (see _max_pool_linear for how it is computed)."""

    def __init__(self, c: int):
        super().__init__()
        self.lin_x = nn.Linear(c, c, bias=False)
        self.lin_rel = nn.Linear(3, c)
        self.norm = nn.LayerNorm(c)

    def forward(self, x, g: _Graph):
        y = _max_pool_linear(self.lin_x, self.lin_rel, x, g.pos, g.nbr, None, g.scale)
        return torch.relu(x + self.norm(y))


class _Down(nn.Module):
    """Sub-sample, then max-pool W [relative xyz, features] over each centre's k neighbours, LN, ReLU."""

    def __init__(self, c_in: int, c_out: int, k: int, sampler: str, scale: float, ratio: float = 0.25):
        super().__init__()
        self.k, self.sampler, self.scale, self.ratio = k, sampler, scale, ratio
        self.lin_x = nn.Linear(c_in, c_out, bias=False)
        self.lin_rel = nn.Linear(3, c_out)
        self.norm = nn.LayerNorm(c_out)

    def forward(self, x, pos, serial: ops.Serialization | None = None):
        """serial: pos's Serialization when the level uses approximate kNN, else None (exact kNN).
        Returns (features, sub-sampled positions, the sub-sampled points' Serialization on pos's grid or None)."""
        m = ops.subsample_count(pos.shape[1], self.ratio)
        if self.sampler == "morton":
            centres = ops.morton_subsample(pos, m, serial)
        else:
            centres = ops.farthest_point_sample(pos, m)
        pos_sub = ops.index_points(pos, centres)
        k = min(self.k, pos.shape[1])
        sub_serial = None
        if serial is not None:
            sub_serial = serial.subset(centres)
            nbr = ops.serial_knn(pos_sub, pos, k, query_serial=sub_serial, ref_serial=serial)[0]
        else:
            nbr = ops.knn(pos_sub, pos, k)[0]
        y = _max_pool_linear(self.lin_x, self.lin_rel, x, pos, nbr, centres, self.scale)
        return torch.relu(self.norm(y)), pos_sub, sub_serial


class _Up(nn.Module):
    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.mlp_sub = _LinLN(c_in, c_out)
        self.mlp = _LinLN(c_out, c_out)

    def forward(self, x, x_sub, pos, pos_sub, serials=None):
        """serials: (Serialization of pos, of pos_sub) on one grid: interpolate from approximate neighbours
        (serial_knn); None: from exact ones."""
        return self.mlp(x) + ops.knn_interpolate(self.mlp_sub(x_sub), pos_sub, pos, k=3,
                                                 approximate=serials is not None, serials=serials)


class PointTransformerNet(nn.Module):
    """Our default segmentation network. (B, N, 3) metres -> (B, N, num_classes). See the module docstring.

    Args:
        num_classes: output classes.
        widths: channels per level (full resolution first).
        ks: neighbours of the attention at each level.
        input_scale_m: metres per normalized unit (fixed, not per cloud).
        approx_above: levels with more points than this use serialized approximate kNN.
    """

    arch = "ptnet"
    min_points = 64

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

    def _graph(self, pos, level, serial):
        k = min(self.ks[level], pos.shape[1] - 1)
        if serial is not None:
            nbr = ops.serial_knn_graph(pos, k, window=8 if k <= 8 else 16, serial=serial)
        else:
            nbr = ops.knn_graph(pos, k)
        return _Graph(pos, nbr, 0.1 * 2 ** level)

    def forward(self, pos: torch.Tensor) -> torch.Tensor:
        pos = (pos - pos.mean(1, keepdim=True)) / self.input_scale_m
        x = self.mlp_input(pos)
        # Levels with many points share one serialization between their graph, pooling and interpolation.
        ser = ops.Serialization(pos) if pos.shape[1] > self.approx_above else None
        g = self._graph(pos, 0, ser)
        x = self.transformer_input(x, g)
        xs, gs, sers, subs = [x], [g], [ser], []
        for i, (down, block) in enumerate(zip(self.transition_down, self.transformers_down)):
            x, pos, sub_ser = down(x, pos, ser)
            subs.append(sub_ser)
            ser = ops.Serialization(pos) if pos.shape[1] > self.approx_above else None
            g = self._graph(pos, i + 1, ser)
            x = block(x, g)
            xs.append(x); gs.append(g); sers.append(ser)
        x = self.transformer_summit(x, gs[-1])
        for i in (2, 1, 0):
            x = self.transition_up[i](xs[i], x, gs[i].pos, gs[i + 1].pos,
                                      None if sers[i] is None else (sers[i], subs[i]))
            x = self.transformers_up[i](x, gs[i])
        return self.mlp_output(x)


NETWORKS = {"reference": ReferencePointTransformer, "ptnet": PointTransformerNet}


def make_network(name: str, num_classes: int = 7) -> nn.Module:
    """Build a network by registry name ("reference" or "ptnet")."""
    if name not in NETWORKS:
        raise ValueError(f"unknown network {name!r}; choose one of {sorted(NETWORKS)}")
    return NETWORKS[name](num_classes=num_classes)


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def finetune_modules(model: nn.Module, n_up: int = 3) -> list[nn.Module]:
    """Modules trained by default fine-tuning: the head and the n_up finest up-sampling stages."""
    mods = [model.mlp_output]
    for i in range(n_up):
        mods += [model.transition_up[i], model.transformers_up[i]]
    return mods
