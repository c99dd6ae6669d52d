"""ptnet's native CPU kernels (systems/native) against torch's operators: the same neighbours, the same
logits to rounding; used only where they may be (inference on float32 CPU clouds), off when told."""

import numpy as np
import pytest
import torch
from native_build import native_kernels_or_skip

from lapclip.diagrams.experiments.bench_segmenter import bench_cloud
from lapclip.systems import native
from lapclip.systems.segmenter import ops, ptnet
from lapclip.systems.segmenter.networks import make_network


@pytest.fixture(scope="module")
def kernels():
    return native_kernels_or_skip()


def _cloud(n, seed):
    rng = np.random.default_rng(seed)
    pts = bench_cloud(n, seed) + rng.normal(0, 1e-4, (n, 3)).astype(np.float32)
    return torch.from_numpy(pts).unsqueeze(0)


@pytest.mark.parametrize("k", [3, 9, 17])
def test_serial_knn_finds_the_same_neighbours(kernels, k):
    ref = torch.rand(1, 3000, 3, generator=torch.Generator().manual_seed(k))
    query = torch.rand(1, 700, 3, generator=torch.Generator().manual_seed(k + 1))
    with torch.inference_mode():
        i_t, d_t = ops.serial_knn(query, ref, k)
        i_n, d_n = ops.serial_knn(query, ref, k, kernels=kernels)
    assert torch.equal(i_t, i_n)
    assert torch.equal(d_t, d_n)  # the same float operations in the same order


def test_gather_max_is_the_max_over_the_neighbours(kernels):
    y = torch.randn(500, 48)
    nbr = torch.randint(0, 500, (200, 9))
    assert torch.equal(kernels.gather_max(y, nbr), y[nbr].amax(1))
    with pytest.raises(RuntimeError, match="out of range"):
        kernels.gather_max(y, torch.full((3, 2), 500, dtype=torch.long))
    with pytest.raises(RuntimeError, match="float32"):
        kernels.gather_max(y.double(), nbr)


@pytest.mark.parametrize("c", [32, 256, 12])  # the 8-lane sums and a width that is not a multiple of 8
def test_layer_norm_relu_is_relu_of_the_residual_plus_layer_norm(kernels, c):
    torch.manual_seed(c)
    norm = torch.nn.LayerNorm(c)
    with torch.no_grad():
        norm.weight.normal_()
        norm.bias.normal_()
    y = 3.0 + 2.0 * torch.randn(700, c)  # an offset mean: the variance is taken about it
    x = torch.randn(700, c)
    with torch.inference_mode():
        for residual in (None, x):
            expected = torch.relu(norm(y) if residual is None else residual + norm(y))
            out = ptnet._norm_relu(norm, y.clone(), residual, kernels)
            assert torch.allclose(out, expected, rtol=1e-5, atol=1e-5), (out - expected).abs().max()
            assert (out == 0).any() and (out > 0).any()
        y_nan = y.clone()
        y_nan[3, 0] = float("nan")
        assert torch.isnan(ptnet._norm_relu(norm, y_nan, None, kernels)[3]).all()  # NaN stays NaN, as torch's
    with pytest.raises(RuntimeError, match="residual"):
        kernels.layer_norm_relu_(y.clone(), norm.weight.detach(), norm.bias.detach(), x[:5], norm.eps)


@pytest.mark.parametrize("c, groups", [(64, 8), (256, 8), (32, 4)])  # the 8-group fast path and the general one
def test_vector_attention_is_the_torch_function(kernels, c, groups):
    torch.manual_seed(c + groups)
    attn = ptnet._VectorAttention(c, groups).eval()
    pos = torch.randn(1, 400, 3)
    nbr = torch.cat([torch.arange(400).view(1, 400, 1), torch.randint(0, 400, (1, 400, 12))], -1)
    x = torch.randn(1, 400, c)
    with torch.inference_mode():
        expected = attn(x, ptnet._Graph(pos, nbr, 0.2))
        got = attn(x, ptnet._Graph(pos, nbr, 0.2, kernels))
    assert got.shape == expected.shape
    assert torch.allclose(got, expected, rtol=1e-4, atol=1e-4), (got - expected).abs().max()


@pytest.mark.parametrize("n, seed", [(4650, 0), (2500, 3)])
def test_forward_matches_torch_operators(kernels, n, seed):
    torch.manual_seed(seed)
    net = make_network("ptnet", 7).eval()
    x = _cloud(n, seed)
    with torch.inference_mode():
        net.use_native = False
        pos = net.normalize(x)
        s_torch, expected = net.structure(pos), net(x)
        net.use_native = True
        s_native, got = net.structure(pos), net(x)
    for a, b in zip(s_torch.nbrs + s_torch.pools + s_torch.centres, s_native.nbrs + s_native.pools + s_native.centres):
        assert torch.equal(a, b)
    for (ia, wa), (ib, wb) in zip(s_torch.interp, s_native.interp):
        assert torch.equal(ia, ib) and torch.equal(wa, wb)
    assert (got - expected).abs().max() < 1e-3 * max(1.0, float(expected.abs().max()))
    assert (got.argmax(-1) == expected.argmax(-1)).float().mean() > 0.999


def test_kernels_only_for_inference_on_cpu_float32(kernels):
    net = make_network("ptnet", 7)
    one = torch.zeros(1, 100, 3)
    with torch.inference_mode():
        assert net.kernels(one) is kernels
        assert net.kernels(one.double()) is None
        net.use_native = False
        assert net.kernels(one) is None
    net.use_native = True
    assert net.kernels(one) is None  # autograd on: training never uses them


def test_turned_off_or_not_built_means_torch(monkeypatch, tmp_path, kernels):
    monkeypatch.setattr(native, "_loaded", {})
    monkeypatch.setenv("LAPCLIP_NATIVE_KERNELS", "0")
    assert native.kernels() is None
    monkeypatch.setattr(native, "_loaded", {})
    monkeypatch.delenv("LAPCLIP_NATIVE_KERNELS")
    monkeypatch.setenv("LAPCLIP_KERNELS_DIR", str(tmp_path))  # nothing built there
    assert native.kernels() is None
    assert native.build_dir().parent == tmp_path


def test_a_batch_and_shared_views_match_torch_operators(kernels):
    torch.manual_seed(5)
    net = make_network("ptnet", 7).eval()
    views = torch.cat([_cloud(1500, 1), _cloud(1500, 2), _cloud(1500, 3)])
    with torch.inference_mode():
        net.use_native = False
        expected, expected_shared = net(views), net.forward_views(views, shared=True, chunk=0)
        net.use_native = True
        got, got_shared = net(views), net.forward_views(views, shared=True, chunk=0)
    assert (got - expected).abs().max() < 1e-3 * max(1.0, float(expected.abs().max()))
    assert (got_shared - expected_shared).abs().max() < 1e-3 * max(1.0, float(expected_shared.abs().max()))
    with torch.inference_mode():
        assert torch.equal(ops.serial_knn(views[1:], views[:2], 5, kernels=kernels)[0],
                           ops.serial_knn(views[1:], views[:2], 5)[0])
