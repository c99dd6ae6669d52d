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
  sorts its Z-order codes once for its graph, its pooling and the interpolation back to it. It lives in
  ptnet.py, its forward pass split into the structure (sub-sampling, neighbourhoods: computed once for all
  test-time views of a cloud) and the learned layers applied on it.

Attribute names shared by both (used by fine-tuning): ``transition_up``, ``transformers_up`` (3 each,
index 0 = finest) and ``mlp_output`` (the head).
"""

from __future__ import annotations

import torch
from torch import nn

from lapclip.systems.segmenter import ops
from lapclip.systems.segmenter.ptnet import PointTransformerNet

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


# Our network: ptnet.py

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
