"""The Cartesian polyline adapter: identity when fresh, gradients, spread hand-off, edge cases."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, TrustConfig, cartesian
from mapdiffusion.adapters.cartesian import PolylineRefiner


class PolylineEncoder(nn.Module):
    """A tiny host: per-point MLP, masked max over points, masked mean over elements."""

    def __init__(self, in_dim=2, hidden=8):
        super().__init__()
        self.point = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.seen_uncertainty = None

    def forward(self, polylines, element_mask=None, point_mask=None, scale=1.0, uncertainty=None):
        self.seen_uncertainty = uncertainty
        b, n, p, _ = polylines.shape
        element_mask = torch.ones(b, n, dtype=torch.bool) if element_mask is None else element_mask
        point_mask = torch.ones(b, n, p, dtype=torch.bool) if point_mask is None else point_mask
        valid = point_mask & element_mask[..., None]
        h = self.point(polylines / 10.0).masked_fill(~valid[..., None], -1e4).amax(2) * scale
        h = h.masked_fill(~element_mask[..., None], 0.0)
        return h.sum(1) / element_mask.sum(1, keepdim=True).clamp(min=1)


def _diffusion(randomise=False, kind="transformer"):
    torch.manual_seed(0)
    model = MapDiffusion(
        MapDiffusionConfig(codec=cartesian(), denoiser=DenoiserConfig(kind=kind, hidden_dim=16, depth=1))
    )
    if randomise:
        with torch.no_grad():
            for p in model.denoiser.parameters():
                if p.abs().max() == 0:
                    p.normal_(0, 0.05)
    return model


def _maps(b=3, n=4, p=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    polylines = torch.randn(b, n, p, 2, generator=g).cumsum(2) * 3
    element_mask = torch.ones(b, n, dtype=torch.bool)
    element_mask[1, 2:] = False  # scenes with different element counts
    element_mask[2, 1:] = False  # a one-element scene
    point_mask = torch.ones(b, n, p, dtype=torch.bool)
    point_mask[0, 1, 4:] = False
    return polylines, element_mask, point_mask


@pytest.mark.parametrize("kind", ["transformer", "unet1d"])
def test_fresh_refiner_gives_the_encoder_output_bit_for_bit(kind):
    torch.manual_seed(1)
    encoder = PolylineEncoder()
    polylines, em, pm = _maps()
    direct = encoder(polylines, em, pm, 2.0)
    model = PolylineRefiner(encoder, _diffusion(kind=kind), num_steps=2)
    assert torch.equal(model(polylines, em, pm, 2.0), direct)
    assert torch.equal(model(polylines, em, pm, scale=2.0), direct)
    assert encoder.seen_uncertainty is None


@pytest.mark.parametrize("shape", [(2, 0, 6, 2), (1, 1, 6, 2)], ids=["empty-maps", "one-element"])
def test_empty_and_one_element_maps(shape):
    torch.manual_seed(1)
    encoder = PolylineEncoder()
    polylines = torch.randn(*shape)
    for randomise in (False, True):
        model = PolylineRefiner(encoder, _diffusion(randomise=randomise), pass_spread=True, num_samples=3)
        out = model(polylines)
        assert out.shape == (shape[0], 8) and torch.isfinite(out).all()
        assert encoder.seen_uncertainty.shape == shape[:3]
    fresh = PolylineRefiner(encoder, _diffusion())
    assert torch.equal(fresh(polylines), encoder(polylines))


def test_host_loss_gradients_reach_the_denoiser():
    encoder = PolylineEncoder()
    diffusion = _diffusion()
    polylines, em, pm = _maps()
    PolylineRefiner(encoder, diffusion)(polylines, em, pm).square().sum().backward()
    grads = [p.grad for p in diffusion.denoiser.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0


@pytest.mark.parametrize("spread_as", ["keyword", "channel"])
def test_spread_is_passed_when_asked(spread_as):
    diffusion = _diffusion(randomise=True)
    polylines, em, pm = _maps()
    encoder = PolylineEncoder(in_dim=3 if spread_as == "channel" else 2)
    seen = {}
    encoder.register_forward_pre_hook(
        lambda m, args, kwargs: seen.update(args=args, kwargs=kwargs), with_kwargs=True
    )
    model = PolylineRefiner(encoder, diffusion, pass_spread=True, num_samples=4, spread_as=spread_as)
    model(polylines, em, pm, refine_kwargs={"generator": torch.Generator().manual_seed(0)})
    x = seen["args"][0]
    expected = model.refine(polylines, em, pm, generator=torch.Generator().manual_seed(0))
    if spread_as == "channel":
        assert x.shape == (3, 4, 6, 3)
        spread = x[..., 2]
        assert torch.equal(x[..., :2], expected.polylines)
    else:
        assert x.shape == (3, 4, 6, 2)
        spread = seen["kwargs"]["uncertainty"]
    assert spread.shape == (3, 4, 6)
    assert torch.equal(spread, expected.spread)
    valid = pm & em[..., None]
    assert (spread[valid] > 0).all() and (spread[~valid] == 0).all()


def test_a_trust_head_hands_on_its_predicted_error_without_sampling():
    torch.manual_seed(0)
    diffusion = MapDiffusion(
        MapDiffusionConfig(
            codec=cartesian(),
            denoiser=DenoiserConfig(kind="transformer", hidden_dim=16, depth=1),
            trust=TrustConfig(hidden_dim=8),
        )
    )
    polylines, em, pm = _maps()
    model = PolylineRefiner(PolylineEncoder(), diffusion, pass_spread=True, num_samples=4)
    calls = []
    diffusion.denoiser.register_forward_hook(lambda *a: calls.append(1))
    out = model.refine(polylines, em, pm)
    assert len(calls) == 1  # the trust head judges the first pass; no samples are drawn
    assert torch.equal(out.spread, diffusion.refine(polylines, em, pm).spread)
    model(polylines, em, pm)
    assert torch.equal(model.encoder.seen_uncertainty, out.spread)


def test_spread_keyword_name_and_clash():
    polylines, em, pm = _maps()

    class Host(nn.Module):
        def forward(self, x, em, pm, sigma):
            return sigma.sum()

    model = PolylineRefiner(
        Host(), _diffusion(randomise=True), pass_spread=True, num_samples=2, spread_key="sigma"
    )
    assert float(model(polylines, em, pm).detach()) > 0
    with pytest.raises(ValueError, match="'sigma' is passed by the refiner"):
        model(polylines, em, pm, sigma=1)


def test_without_masks_the_encoder_gets_only_the_polylines():
    class Host(nn.Module):
        def forward(self, x, *rest):
            assert rest == (7,)
            return x

    polylines, em, pm = _maps()
    out = PolylineRefiner(Host(), _diffusion(), pass_masks=False)(polylines, em, pm, 7)
    assert torch.equal(out, polylines)


def test_diffusion_loss_matches_the_core_loss_and_trains():
    diffusion = _diffusion(randomise=True)
    model = PolylineRefiner(PolylineEncoder(), diffusion)
    polylines, em, pm = _maps()
    target = polylines + 0.3
    loss = model.diffusion_loss(polylines, target, em, pm, generator=torch.Generator().manual_seed(0))
    ref = diffusion.loss(polylines, target, em, pm, generator=torch.Generator().manual_seed(0))
    assert torch.equal(loss, ref)
    loss.backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in diffusion.parameters())


def test_batched_refinement_equals_per_scene_refinement():
    """Scenes with different element counts do not leak into each other."""
    diffusion = _diffusion(randomise=True).eval()
    model = PolylineRefiner(PolylineEncoder(), diffusion)
    polylines, em, pm = _maps()
    batched = model.refine(polylines, em, pm).polylines
    for b in range(3):
        n = int(em[b].sum())
        alone = model.refine(polylines[b : b + 1, :n], em[b : b + 1, :n], pm[b : b + 1, :n]).polylines
        torch.testing.assert_close(batched[b : b + 1, :n], alone, rtol=1e-5, atol=1e-5)


def test_bad_construction():
    with pytest.raises(ValueError, match="spread_as must be one of"):
        PolylineRefiner(PolylineEncoder(), _diffusion(), spread_as="mask")
    with pytest.raises(ValueError, match="num_samples must be an integer >= 1"):
        PolylineRefiner(PolylineEncoder(), _diffusion(), num_samples=0)
    with pytest.raises(TypeError, match="encoder must be an nn.Module"):
        PolylineRefiner(lambda x: x, _diffusion())
    with pytest.raises(ValueError, match=r"online must have shape \(B, N, P, D=2\)"):
        PolylineRefiner(PolylineEncoder(), _diffusion())(torch.zeros(1, 2, 5, 3))
