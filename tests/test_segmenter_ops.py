"""Point ops of the segmenter: kNN, FPS, Morton sampling, scatter, interpolation."""

import numpy as np
import pytest
import torch

from lapclip.systems.segmenter import ops


def _cloud(B=2, N=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(B, N, 2, generator=g)
    return torch.cat([u * 0.2, 0.01 * torch.sin(u[..., :1] * 30)], -1)


def test_knn_matches_brute_force_and_chunks():
    q, r = _cloud(2, 50, 1), _cloud(2, 120, 2)
    idx, d2 = ops.knn(q, r, 5, chunk_elements=200)  # forces several chunks
    full = ((q.unsqueeze(2) - r.unsqueeze(1)) ** 2).sum(-1)
    ref_d, ref_i = full.sort(-1)
    assert torch.allclose(d2, ref_d[..., :5], atol=1e-6)
    assert torch.equal(idx, ref_i[..., :5])


def test_knn_graph_self_first_and_excluded_from_rest():
    p = _cloud(1, 100)
    g = ops.knn_graph(p, 8)
    assert g.shape == (1, 100, 9)
    assert torch.equal(g[0, :, 0], torch.arange(100))
    assert not (g[0, :, 1:] == torch.arange(100).unsqueeze(1)).any()


def test_fps_deterministic_and_farthest():
    p = _cloud(2, 200)
    a = ops.farthest_point_sample(p, 20)
    assert torch.equal(a, ops.farthest_point_sample(p, 20))
    for b in range(2):
        pts = p[b].numpy()
        first = np.argmax(((pts - pts.mean(0)) ** 2).sum(1))
        assert a[b, 0] == first
        # each next sample is the point farthest from those already chosen
        chosen = [int(a[b, 0])]
        for i in range(1, 20):
            d = np.min(((pts[:, None] - pts[chosen][None]) ** 2).sum(-1), 1)
            assert int(a[b, i]) == int(np.argmax(d))
            chosen.append(int(a[b, i]))
    assert len(set(a[0].tolist())) == 20


def test_morton_codes_interleave_bits():
    # Bit b of axis a lands at bit 3 b + a (checked against a plain loop over bits), up to 20 bits.
    g = torch.Generator().manual_seed(3)
    for bits in (4, 10, 16, 20):
        q = torch.randint(0, 2 ** bits, (1, 200, 3), generator=g)
        code = ops._morton_from_grid(q.double(), torch.zeros(1, 1, 3, dtype=torch.float64),
                                     torch.full((1, 1, 1), float(2 ** bits - 1), dtype=torch.float64), bits)
        want = torch.zeros(1, 200, dtype=torch.long)
        for b in range(bits):
            for a in range(3):
                want |= ((q[..., a] >> b) & 1) << (3 * b + a)
        assert torch.equal(code, want)


def test_morton_subsample_unique_and_spread():
    p = _cloud(1, 1000)
    idx = ops.morton_subsample(p, 250)
    assert len(set(idx[0].tolist())) == 250
    # evenly spread: every point has a sample within a few mean spacings
    d = ((p[0].unsqueeze(1) - p[0, idx[0]].unsqueeze(0)) ** 2).sum(-1).min(1).values.sqrt()
    assert d.max() < 0.05


def test_serial_knn_recall_and_self():
    p = _cloud(1, 3000)
    approx = ops.serial_knn_graph(p, 16)
    exact = ops.knn_graph(p, 16)
    assert torch.equal(approx[0, :, 0], torch.arange(3000))
    recall = (approx.unsqueeze(-1) == exact.unsqueeze(-2)).any(-1).float().mean()
    assert recall > 0.8
    # no duplicate neighbours in a row
    s, _ = approx.sort(-1)
    assert not (s[..., 1:] == s[..., :-1]).any()


def test_scatter_max_mean():
    src = torch.tensor([[1.0, -2.0], [3.0, 5.0], [-1.0, 0.0], [2.0, 2.0]])
    index = torch.tensor([0, 0, 2, 2])
    mx = ops.scatter_max(src, index, 3)
    mn = ops.scatter_mean(src, index, 3)
    assert torch.equal(mx, torch.tensor([[3.0, 5.0], [0.0, 0.0], [2.0, 2.0]]))
    assert torch.allclose(mn, torch.tensor([[2.0, 1.5], [0.0, 0.0], [0.5, 1.0]]))


def test_knn_interpolate_exact_at_sources_and_weighted_between():
    pos_sub = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]]])
    x_sub = torch.tensor([[[1.0], [3.0], [100.0]]])
    out = ops.knn_interpolate(x_sub, pos_sub, pos_sub, k=3)
    assert torch.allclose(out, x_sub, atol=1e-4)
    mid = ops.knn_interpolate(x_sub, pos_sub, torch.tensor([[[0.5, 0, 0]]]), k=2)
    assert torch.allclose(mid, torch.tensor([[[2.0]]]))


def test_voxel_grid_sample():
    pts = torch.tensor([[0.0, 0, 0], [0.001, 0, 0], [0.01, 0, 0]])
    centres, vox = ops.voxel_grid_sample(pts, 0.003)
    assert len(centres) == 2 and vox[0] == vox[1] != vox[2]
    assert torch.allclose(centres[vox[0]], torch.tensor([0.0005, 0, 0]))


def test_bad_arguments():
    p = _cloud(1, 10)
    with pytest.raises(ValueError):
        ops.knn(p, p, 11)
    with pytest.raises(ValueError):
        ops.farthest_point_sample(p, 0)


def test_shared_serialization_gives_the_same_neighbours():
    # A level's Serialization, and its subset for the sub-sampled points, must reproduce what serial_knn
    # computes on its own (the network shares them between graph, pooling and interpolation).
    p = _cloud(2, 2000, 3)
    ser = ops.Serialization(p)
    centres = ops.morton_subsample(p, 500, ser)
    assert torch.equal(centres, ops.morton_subsample(p, 500))
    sub = ops.index_points(p, centres)
    sub_ser = ser.subset(centres)
    for query, ref, qs, rs, k in ((sub, p, sub_ser, ser, 16), (p, sub, ser, sub_ser, 3), (p, p, ser, ser, 9)):
        shared = ops.serial_knn(query, ref, k, query_serial=qs, ref_serial=rs)
        alone = ops.serial_knn(query, ref, k)
        assert torch.equal(shared[0], alone[0]) and torch.allclose(shared[1], alone[1])
    with pytest.raises(ValueError, match="both serializations"):
        ops.serial_knn(sub, p, 4, ref_serial=ser)
    with pytest.raises(ValueError, match="does not match"):
        ops.serial_knn(sub, p, 4, query_serial=ser, ref_serial=ser)


def test_serial_knn_small_k_path_agrees_with_topk_path():
    # k <= 4 selects by repeated min, larger k by topk: the first columns must agree, nearest first, no repeats.
    q, r = _cloud(1, 800, 4), _cloud(1, 900, 5)
    small_i, small_d = ops.serial_knn(q, r, 3)
    big_i, big_d = ops.serial_knn(q, r, 12)
    assert torch.allclose(small_d, big_d[..., :3])
    assert (small_i == big_i[..., :3]).float().mean() > 0.999  # ties may order differently
    assert (small_d[..., 1:] >= small_d[..., :-1]).all()
    s, _ = small_i.sort(-1)
    assert not (s[..., 1:] == s[..., :-1]).any()
    exact_d = ops.knn(q, r, 3)[1]
    assert (small_d >= exact_d - 1e-7).all()  # never nearer than the true neighbours


def _serial_knn_as_written(query, ref, k, window):
    """serial_knn's definition, step by step: each curve's 2 * window candidates around the query's place,
    second-curve candidates already in the first window dropped, the k nearest kept."""
    ser = ops.Serialization(ref, grid=ops._grid_for(query, ref))
    qser = ops.Serialization(query, grid=(ser.lo, ser.span))
    N, W2 = ref.shape[1], 2 * window
    cands, starts = [], []
    for c in range(len(ops.SERIAL_SHIFTS)):
        sorted_r, order_r = ser.sorted(c)
        start = (torch.searchsorted(sorted_r, qser.codes[c]) - window).clamp(0, N - W2)
        cands.append(torch.gather(order_r, 1, (start.unsqueeze(-1) + torch.arange(W2)).reshape(1, -1))
                     .reshape(1, -1, W2))
        starts.append(start)
    r = torch.gather(ser.rank(0), 1, cands[1].reshape(1, -1)).reshape(cands[1].shape) - starts[0].unsqueeze(-1)
    cand = torch.cat(cands, -1)
    d2 = ((ops.index_points(ref, cand) - query.unsqueeze(2)) ** 2).sum(-1)
    d2[..., W2:][(r >= 0) & (r < W2)] = float("inf")
    d, j = torch.topk(d2, k, dim=-1, largest=False, sorted=True)
    return torch.gather(cand, -1, j), d


@pytest.mark.parametrize("k, window", [(16, 16), (9, 8), (3, 16)])
def test_serial_knn_equals_its_definition(k, window):
    # serial_knn computes distances on windows of the curves' sorted orders and maps back only the k chosen.
    p = _cloud(1, 2500, 7)
    q = p[:, ::4].contiguous()
    for query in (q, p):
        idx, d2 = ops.serial_knn(query, p, k, window=window)
        want_i, want_d = _serial_knn_as_written(query, p, k, window)
        assert torch.allclose(d2, want_d, atol=1e-9)
        assert (torch.sort(idx, -1)[0] == torch.sort(want_i, -1)[0]).float().mean() > 0.999  # ties aside
