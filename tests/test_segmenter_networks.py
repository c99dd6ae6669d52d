"""Networks: parameter count of the reference, shapes, determinism, invariances, registry."""

import pytest
import torch

from lapclip.systems.segmenter.networks import count_parameters, finetune_modules, make_network
from lapclip.systems.segmenter.train import set_trainable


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
