import pytest
import torch

from mapdiffusion.denoisers.trust import TrustConfig, TrustHead, _second_difference


def _head(seed=0, num_classes=3):
    torch.manual_seed(seed)
    return TrustHead(TrustConfig(hidden_dim=16), 2, num_classes, feature_scale=0.03, spread_scale=1.2)


def _inputs(b=2, n=5, p=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(b, n, p, 2, generator=g)
    corr = 0.03 * torch.randn(b, n, p, 2, generator=g)
    em = torch.ones(b, n, dtype=torch.bool)
    em[1, -1] = False
    pm = torch.ones(b, n, p, dtype=torch.bool)
    pm[0, 0, -2:] = False
    cls = torch.randint(0, 3, (b, n), generator=g)
    return z, corr, em, pm, cls


def test_shapes_and_padding():
    head = _head()
    z, corr, em, pm, cls = _inputs()
    logit, log_spread = head(z, corr, em, pm, cls)
    assert logit.shape == (2, 5, 2) and log_spread.shape == (2, 5, 8)
    assert (logit[1, -1] == 0).all() and (log_spread[0, 0, -2:] == 0).all()
    # what sits in padded slots changes nothing
    z2, corr2 = z.clone(), corr.clone()
    z2[1, -1] = 99.0
    corr2[0, 0, -2:] = -5.0
    logit2, spread2 = head(z2, corr2, em, pm, cls)
    assert torch.allclose(logit, logit2, atol=1e-6) and torch.allclose(log_spread, spread2, atol=1e-6)


def test_element_permutation_permutes_the_outputs():
    head = _head()
    z, corr, em, pm, cls = _inputs()
    perm = torch.tensor([3, 0, 4, 1, 2])
    logit, log_spread = head(z, corr, em, pm, cls)
    logit_p, spread_p = head(z[:, perm], corr[:, perm], em[:, perm], pm[:, perm], cls[:, perm])
    assert torch.allclose(logit[:, perm], logit_p, atol=1e-5)
    assert torch.allclose(log_spread[:, perm], spread_p, atol=1e-5)


def test_batch_independence_and_gradients():
    head = _head()
    z, corr, em, pm, cls = _inputs()
    logit, log_spread = head(z, corr, em, pm, cls)
    one = head(z[:1], corr[:1], em[:1], pm[:1], cls[:1])
    assert torch.allclose(logit[:1], one[0], atol=1e-6) and torch.allclose(log_spread[:1], one[1], atol=1e-6)
    _, _, aux = head(z, corr, em, pm, cls, aux=True)  # the auxiliary spread (training only)
    (logit.sum() + log_spread.sum() + aux.sum()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())


def test_the_spread_starts_near_its_scale():
    head = _head()
    with torch.no_grad():
        for p in [*head.spread_out.parameters(), *head.spread[-1].parameters()]:
            p.zero_()
    z, corr, em, pm, cls = _inputs()
    for log_spread in head(z, corr, em, pm, cls, aux=True)[1:]:  # returned, and auxiliary
        assert torch.allclose(log_spread[pm & em[..., None]].exp(), torch.tensor(1.2))


def test_second_difference_reads_roughness_and_skips_padding():
    z = torch.zeros(1, 1, 5, 2)
    z[0, 0, :, 0] = torch.arange(5.0)  # a straight line: no roughness
    pm = torch.ones(1, 1, 5, dtype=torch.bool)
    assert torch.equal(_second_difference(z, pm), torch.zeros_like(z))
    z[0, 0, 2, 1] = 1.0
    d2 = _second_difference(z, pm)
    assert d2[0, 0, 2, 1] == -2.0 and d2[0, 0, 1, 1] == 1.0 and d2[0, 0, 0].abs().sum() == 0
    pm[0, 0, 3] = False
    assert _second_difference(z, pm)[0, 0, 2:].abs().sum() == 0


@pytest.mark.parametrize("kwargs", [dict(hidden_dim=0), dict(smoothing=-1.0), dict(smoothing=float("inf"))])
def test_bad_config(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        TrustConfig(**kwargs)


def test_two_candidates_without_smoothing_and_four_with():
    assert TrustConfig().num_candidates == 2 and TrustConfig(smoothing=1.0).num_candidates == 4
    head = TrustHead(TrustConfig(hidden_dim=8, smoothing=1.0), 2, 0, 0.03, 1.0)
    z, corr, em, pm, _ = _inputs()
    assert head(z, corr, em, pm)[0].shape == (2, 5, 4)
