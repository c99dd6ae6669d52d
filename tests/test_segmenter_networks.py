"""Networks: parameter count of the reference, shapes, determinism, invariances, registry."""

import pytest
import torch

from lapclip.systems.segmenter.networks import count_parameters, finetune_modules, make_network
from lapclip.systems.segmenter.training.trainer import set_trainable


def _cloud(B=1, N=500, seed=0):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(B, N, 2, generator=g)
    return torch.cat([u * 0.2 - 0.1, 1.3 + 0.01 * torch.sin(u[..., :1] * 30)], -1)


def test_reference_parameter_count_matches_kirurc():
    assert count_parameters(make_network("reference", 7)) == 1_239_815
    assert count_parameters(make_network("reference", 3)) == 1_239_555


def test_reference_default_finetune_trainable_count():
    m = make_network("reference", 7)
    set_trainable(m, "finetune", 3)
    assert count_parameters(m, trainable_only=True) == 220_807


@pytest.mark.parametrize("arch", ["reference", "ptnet"])
def test_shapes_and_determinism(arch):
    torch.manual_seed(0)
    m = make_network(arch, 7).eval()
    x = _cloud(2, 400)
    with torch.inference_mode():
        a, b = m(x), m(x)
    assert a.shape == (2, 400, 7) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert torch.isfinite(a).all()


def test_ptnet_single_cloud_independent_of_batch_and_translation():
    torch.manual_seed(0)
    m = make_network("ptnet", 7).eval()
    x = _cloud(2, 400)
    with torch.inference_mode():
        both = m(x)
        alone = m(x[1:])
        moved = m(x[1:] + torch.tensor([0.3, -0.2, 0.5]))
    assert torch.allclose(both[1:], alone, atol=1e-5)
    assert torch.allclose(moved, alone, atol=1e-3)


def test_ptnet_uses_metric_scale():
    # Unlike the reference (per-cloud L-inf scaling), a scaled cloud is a different input for ptnet.
    torch.manual_seed(0)
    x = _cloud(1, 300)
    p = make_network("ptnet", 7).eval()
    r = make_network("reference", 7).eval()
    c = x.mean(1, keepdim=True)
    with torch.inference_mode():
        assert not torch.allclose(p(x), p((x - c) * 2 + c), atol=1e-3)
        assert torch.allclose(r(x), r((x - c) * 2 + c), atol=1e-4)


def test_registry_and_finetune_modules():
    with pytest.raises(ValueError, match="unknown network"):
        make_network("pointnet")
    m = make_network("ptnet", 7)
    assert len(finetune_modules(m)) == 7
    set_trainable(m, "finetune", 3)
    trainable = {n.split(".")[0] for n, p in m.named_parameters() if p.requires_grad}
    assert trainable == {"mlp_output", "transition_up", "transformers_up"}


def test_ptnet_fast_formulations_equal_the_textbook_formulas():
    # _LocalBlock/_Down pool max_j(W_x x_j + W_r (p_j - p_i)/s + b) and the attention applies its first layer
    # to q, k and delta separately; both must equal the formula written out pair by pair.
    from lapclip.systems.segmenter import ops
    from lapclip.systems.segmenter import ptnet as networks
    torch.manual_seed(0)
    pos = _cloud(2, 300, 1)
    pos = (pos - pos.mean(1, keepdim=True)) / 0.1  # normalized units, as inside the network
    x = torch.randn(2, 300, 32)
    nbr = ops.knn_graph(pos, 8)
    g = networks._Graph(pos, nbr, 0.1)
    rel = (ops.index_points(pos, nbr) - pos.unsqueeze(2)) / 0.1
    blk = networks._LocalBlock(32)
    textbook = torch.relu(x + blk.norm((ops.index_points(blk.lin_x(x), nbr) + blk.lin_rel(rel)).amax(2)))
    assert torch.allclose(blk(x, g), textbook, atol=1e-5)

    att = networks._VectorAttention(32)
    q, k, v = att.qkv(x).chunk(3, dim=-1)
    delta = att.pos_nn(rel)
    w = torch.softmax(att.attn_nn(q.unsqueeze(2) - ops.index_points(k, nbr) + delta), dim=2)
    val = (ops.index_points(v, nbr) + delta).reshape(2, 300, 9, 8, 4)
    textbook = (val * w.unsqueeze(-1)).sum(2).reshape(2, 300, 32)
    with torch.no_grad():
        assert torch.allclose(att(x, g), textbook, atol=1e-5)
    assert torch.allclose(att(x, g), textbook, atol=1e-5)  # with autograd (no in-place path)

    down = networks._Down(32, 64, 16, "morton", 0.1)
    y, pos_sub, _ = down(x, pos, None)
    centres = ops.morton_subsample(pos, 75)
    nb = ops.knn(pos_sub, pos, 16)[0]
    r = (ops.index_points(pos, nb) - pos_sub.unsqueeze(2)) / 0.1
    textbook = torch.relu(down.norm((ops.index_points(down.lin_x(x), nb) + down.lin_rel(r)).amax(2)))
    assert torch.equal(pos_sub, ops.index_points(pos, centres))
    assert torch.allclose(y, textbook, atol=1e-5)


def test_reference_eval_uses_the_clouds_own_batch_statistics():
    # The reference's near-constant features make running statistics useless (see networks.py); eval mode
    # must normalize like training does, on the cloud's own statistics, and must not touch running stats.
    torch.manual_seed(0)
    m = make_network("reference", 7)
    x = _cloud(1, 400, 3)
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.running_mean.fill_(0.3)  # stale statistics, as after a lagging EMA
            mod.running_var.fill_(1e-9)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    with torch.no_grad():
        m.train()
        y_train = m(x)
        m.load_state_dict(before)
        m.eval()
        y_eval = m(x)
    assert torch.allclose(y_eval, y_train, atol=1e-5)
    assert all(torch.equal(before[k], v) for k, v in m.state_dict().items())  # eval updated nothing
    with torch.no_grad():
        assert torch.equal(m(x), y_eval)  # deterministic


def test_ptnet_forward_is_structure_then_apply_and_views_may_share_the_structure():
    # forward = apply(structure): bitwise. forward_views: each view its own structure, view by view = the batch
    # forward (to 1e-5: other batch shapes); shared: every view is apply(view, structure of view 0), view 0 is
    # forward(cloud), and an unrotated copy equals view 0.
    from lapclip.systems.segmenter.tta import test_time_copies
    torch.manual_seed(0)
    m = make_network("ptnet", 7).eval()
    x = _cloud(1, 1500, 5)  # > approx_above: serialized neighbourhoods at full resolution
    views = torch.from_numpy(test_time_copies(x[0].numpy(), 4, 20.0))
    views[3] = views[0]
    with torch.inference_mode():
        pos = m.normalize(x)
        s = m.structure(pos)
        assert torch.equal(m(x), m.apply(pos, s))
        own, batch = m.forward_views(views), m(views)
        fv = m.forward_views(views, shared=True)
        fv_all = m.forward_views(views, shared=True, chunk=0)
        one = m(views[:1])
        rot = m.apply(m.normalize(views[2:3]), m.structure(m.normalize(views[:1])))
    assert own.shape == fv.shape == (4, 1500, 7) and torch.allclose(own, batch, atol=1e-5)
    assert torch.allclose(fv[0], one[0], atol=1e-5) and torch.allclose(fv[3], fv[0], atol=1e-5)
    assert torch.allclose(fv_all, fv, atol=1e-5) and torch.allclose(fv[2], rot[0], atol=1e-5)
    assert not torch.allclose(fv[1], fv[0], atol=1e-3)  # a rotated view is another input
    assert not torch.allclose(fv[1], own[1], atol=1e-3)  # and its own structure another structure
    assert [n.shape[1] for n in s.nbrs] == [1500, 375, 94, 24] and s.pools[0].shape == (1, 375, 16)
    assert all(torch.allclose(w.sum(-1), torch.ones(())) for _, w in s.interp)


def test_ptnet_inference_kernels_equal_the_autograd_formulas():
    # Without autograd the max-pool and the interpolation gather one neighbour column at a time.
    from lapclip.systems.segmenter import ops
    from lapclip.systems.segmenter.ptnet import _gather_max
    torch.manual_seed(0)
    y = torch.randn(2, 200, 16, requires_grad=True)
    nbr = torch.randint(0, 200, (2, 50, 9))
    w = torch.rand(2, 50, 3)
    w = w / w.sum(-1, keepdim=True)
    with torch.no_grad():
        assert torch.equal(_gather_max(y, nbr), ops.index_points(y, nbr).amax(2))
        fast = ops.interpolate(y, nbr[..., :3], w)
    slow = ops.interpolate(y, nbr[..., :3], w)  # autograd path: the formula as written
    assert slow.requires_grad and torch.allclose(fast, slow.detach(), atol=1e-6)
    # one structure for several clouds: index rows (1, ...) broadcast over the batch
    shared = ops.index_points(y.detach(), nbr[:1])
    assert torch.equal(shared[1], ops.index_points(y.detach()[1:], nbr[:1])[0])
    with pytest.raises(ValueError, match="index rows"):
        ops.index_points(y.detach(), torch.zeros(3, 4, dtype=torch.long))


def test_ptnet_training_gradients_flow_through_the_structure_split():
    torch.manual_seed(0)
    m = make_network("ptnet", 7).train()
    x = _cloud(2, 700, 6)
    m(x).square().mean().backward()
    grads = [p.grad for p in m.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) > 0 for g in grads) >= len(grads) - 2
