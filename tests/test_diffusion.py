import pytest
import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, cartesian, polar
from mapdiffusion.schedules import Prediction


def _model(kind="transformer", prediction="x0", codec=None, randomise=True, **cfg):
    torch.manual_seed(0)
    model = MapDiffusion(
        MapDiffusionConfig(
            codec=codec or cartesian(),
            denoiser=DenoiserConfig(kind=kind, hidden_dim=32, depth=1, **cfg),
            t_trunc=20,
            prediction=prediction,
        )
    )
    if randomise:
        with torch.no_grad():
            for p in model.denoiser.parameters():
                if p.abs().max() == 0:
                    p.normal_(0, 0.05)
    return model


def _map(b=2, n=4, p=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, p, 2, generator=g) * 10


@pytest.mark.parametrize("kind", ["unet1d", "transformer"])
@pytest.mark.parametrize("start", ["deterministic", "noised"])
def test_fresh_refiner_returns_its_input_bit_for_bit(kind, start):
    model = _model(kind, randomise=False)
    online = _map()
    out = model.refine(online, num_steps=5, start="deterministic")
    assert torch.equal(out.refined, online)
    assert out.timesteps.tolist() == [20, 16, 12, 8, 4, 0]
    if start == "noised":  # a fresh refiner then returns the noised start, not the input
        noised = model.refine(online, num_steps=1, start="noised", generator=torch.Generator().manual_seed(0))
        assert not torch.equal(noised.refined, online)


@pytest.mark.parametrize("kind", ["unet1d", "transformer"])
@pytest.mark.parametrize("start", ["deterministic", "noised"])
def test_a_map_with_no_valid_element_comes_back_as_given(kind, start):
    model = _model(kind)
    online = _map()
    none = torch.zeros(online.shape[:2], dtype=torch.bool)
    out = model.refine(online, element_mask=none, num_steps=3, start=start, generator=torch.Generator())
    assert torch.equal(out.refined, online)
    assert torch.equal(out.timesteps, model.truncation.inference_timesteps(3))


def test_the_denoiser_never_receives_the_target():
    model = _model()
    seen = []
    hook = model.denoiser.register_forward_pre_hook(
        lambda mod, args, kwargs: seen.append((args, kwargs)), with_kwargs=True
    )
    online = _map()
    for target in (_map(seed=1), _map(seed=2)):
        model.loss(online, target, generator=torch.Generator().manual_seed(0))
    hook.remove()
    (args1, kw1), (args2, kw2) = seen
    for a, b in zip(list(args1) + list(kw1.values()), list(args2) + list(kw2.values())):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b), "a denoiser input depends on the target"


@pytest.mark.parametrize("prediction", list(Prediction))
def test_loss_of_an_identity_refiner_matches_the_closed_form(prediction):
    # a fresh refiner predicts x̂0 = x̃_t = z + σ_t·ε; asked to denoise toward the online map itself
    # (no target) its per-point error is σ²‖ε‖² (x0), ‖ε‖² (ε) or ‖ε‖²/ᾱ (v)
    model = _model(prediction=prediction.value, randomise=False)
    online = _map()
    loss = model.loss(online, generator=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)
    t = torch.randint(1, model.truncation.t_trunc + 1, (2,), generator=g)
    eps = torch.randn(online.shape, generator=g)
    per_point = (eps**2).sum(-1)
    sigma2 = model.schedule.sigma(t, like=per_point).double() ** 2
    ab = model.schedule.alpha_bar(t, like=per_point).double()
    factor = {"x0": sigma2, "epsilon": torch.ones_like(ab), "v": 1 / ab}[prediction.value]
    expected = (per_point.double() * factor).mean()
    torch.testing.assert_close(loss.double(), expected, rtol=1e-4, atol=1e-7)


def test_loss_reductions_and_masking():
    online, target = _map(), _map(seed=3)
    em = torch.ones(2, 4, dtype=torch.bool)
    em[0, 2:] = False
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    model = _model()
    base = model.loss(online, target, element_mask=em, generator=g())
    garbage = target.clone()
    garbage[0, 2:] = 1e6
    online_g = online.clone()
    online_g[0, 2:] = float("nan")
    assert torch.equal(model.loss(online_g, garbage, element_mask=em, generator=g()), base)
    summed = MapDiffusion(MapDiffusionConfig(**{**model.config.__dict__, "loss_reduction": "sum"}))
    summed.load_state_dict(model.state_dict())
    # "sum" = per-scene sum over valid points, averaged over scenes; "mean" = per valid point
    n_valid = (em[..., None].expand(2, 4, 20)).sum()
    torch.testing.assert_close(
        summed.loss(online, target, element_mask=em, generator=g()), base * n_valid / 2
    )


def test_loss_trains_the_refiner_toward_the_target():
    from mapdiffusion.synthetic import synthetic_batch

    torch.manual_seed(0)
    model = MapDiffusion(
        MapDiffusionConfig(denoiser=DenoiserConfig(kind="unet1d", hidden_dim=32, depth=1), t_trunc=5)
    )
    batch = synthetic_batch(32, seed=0)
    target, em = torch.tensor(batch.points), torch.tensor(batch.element_mask)
    online = target + torch.randn_like(target) * 0.3
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    for _ in range(300):
        idx = torch.randint(0, 32, (16,))
        opt.zero_grad()
        model.loss(online[idx], target[idx], element_mask=em[idx]).backward()
        opt.step()
    with torch.no_grad():
        refined = model.refine(online, element_mask=em).refined
    before = (online - target).norm(dim=-1)[em].mean()
    after = (refined - target).norm(dim=-1)[em].mean()
    assert after < 0.85 * before


def test_gradients_flow_from_refine_to_the_denoiser():
    model = _model()
    model.refine(_map(), num_steps=2).refined.sum().backward()
    assert all(p.grad is not None for p in model.denoiser.parameters())


def test_sample_returns_k_hypotheses_and_their_spread():
    model = _model()
    out = model.sample(_map(), num_samples=5, num_steps=2, generator=torch.Generator().manual_seed(0))
    assert out.samples.shape == (5, 2, 4, 20, 2)
    assert out.spread.shape == (2, 4, 20) and (out.spread > 0).all()
    manual = ((out.samples - out.mean[None]) ** 2).sum(-1).mean(0).sqrt()
    torch.testing.assert_close(out.spread, manual, atol=1e-5, rtol=1e-4)


def test_polar_codec_end_to_end():
    model = _model(codec=polar())
    x = torch.stack(
        [torch.rand(2, 3, 8) * 40, (torch.rand(2, 3, 8) - 0.5) * 6.2, (torch.rand(2, 3, 8) - 0.5) * 6.2], -1
    )
    out = model.refine(x, num_steps=2).refined
    assert out.shape == x.shape and (out[..., 0] >= 0).all() and (out[..., 1:].abs() <= torch.pi).all()
    assert torch.isfinite(model.loss(x, x)).all()


def test_padded_inputs_are_returned_untouched():
    model = _model()
    online = _map()
    pm = torch.ones(2, 4, 20, dtype=torch.bool)
    pm[1, 0, 15:] = False
    online[1, 0, 15:] = float("nan")
    out = model.refine(online, point_mask=pm).refined
    assert torch.isnan(out[1, 0, 15:]).all() and torch.isfinite(out[pm]).all()


def test_set_valued_inputs_with_min_points_one():
    model = MapDiffusion(
        MapDiffusionConfig(codec=polar(), denoiser=DenoiserConfig(hidden_dim=16, depth=1), min_points=1)
    )
    x = torch.rand(3, 7, 1, 3)
    assert torch.equal(model.refine(x).refined, x)
    assert torch.isfinite(model.loss(x, x))


def test_regression_ablation_feeds_the_online_map_at_t_trunc():
    model = _model()
    seen = []
    hook = model.denoiser.register_forward_pre_hook(lambda mod, args: seen.append(args), with_kwargs=False)
    online = _map()
    model.loss(online, online + 1.0, noise=False)
    hook.remove()
    sample, t = seen[0][0], seen[0][1]
    assert t.tolist() == [model.truncation.t_trunc] * 2
    ab = model.schedule.alpha_bar(t, like=online)
    torch.testing.assert_close(sample, ab.sqrt() * model.codec.encode(online))


def test_deterministic_fraction_trains_the_deterministic_start_state():
    model = _model()
    online, target = _map(b=64), _map(b=64, seed=1)
    seen = []
    hook = model.denoiser.register_forward_pre_hook(lambda mod, args: seen.append(args), with_kwargs=False)
    model.loss(online, target, generator=torch.Generator().manual_seed(0), deterministic_fraction=0.5)
    hook.remove()
    sample, t = seen[0][0], seen[0][1]
    ab = model.schedule.alpha_bar(t, like=online)
    z = model.codec.encode(online)
    start = t == model.truncation.t_trunc
    clean = (sample - ab.sqrt() * z).flatten(1).abs().amax(1) < 1e-6
    # the scenes given the un-noised online map are at t_trunc, and about half of them
    assert clean.any() and (~clean).any()
    assert bool((start | ~clean).all())
    assert 16 < int(clean.sum()) < 48


def test_deterministic_fraction_limits_match_the_paper_and_the_ablation():
    model = _model()
    online, target = _map(), _map(seed=1)

    def loss(**kw):
        return model.loss(online, target, generator=torch.Generator().manual_seed(3), **kw)

    torch.testing.assert_close(loss(deterministic_fraction=0.0), loss(), rtol=0, atol=0)
    torch.testing.assert_close(loss(deterministic_fraction=1.0), loss(noise=False), rtol=0, atol=0)
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="deterministic_fraction"):
            loss(deterministic_fraction=bad)


def test_context_polylines_reach_the_denoiser_in_loss_refine_and_sample():
    torch.manual_seed(0)
    den = DenoiserConfig(kind="unet1d", hidden_dim=16, depth=1, neighbours=3, context_polylines=True)
    model = MapDiffusion(MapDiffusionConfig(codec=cartesian((30.0, 30.0)), denoiser=den, t_trunc=5))
    with torch.no_grad():  # the zero-initialised output layer would block every gradient
        for p in model.parameters():
            if p.abs().max() == 0:
                p.normal_(0, 0.05)
    online, gt = torch.randn(2, 3, 8, 2), torch.randn(2, 3, 8, 2)
    tracks = torch.randn(2, 4, 6, 2) * 5
    model.loss(online, gt, context_polylines=tracks).backward()
    assert model.denoiser.neighbours.context_emb.grad.abs().sum() > 0
    a = model.refine(online, context_polylines=tracks).refined
    b = model.refine(online, context_polylines=tracks + 3.0).refined
    assert a.shape == online.shape and not torch.allclose(a, b)
    s = model.sample(
        online, num_samples=2, context_polylines=tracks, generator=torch.Generator().manual_seed(0)
    )
    assert s.samples.shape == (2, *online.shape)
    with pytest.raises(ValueError, match=r"context_polylines must have shape \(B=2, M, S, D=2\)"):
        model.refine(online, context_polylines=tracks[:1])


def test_loss_draws_reproduce_the_generator_and_split_by_rows():
    model = _model()
    online = torch.randn(4, 5, 20, 2)
    target = online + 0.1 * torch.randn_like(online)
    for frac in (0.0, 0.5):
        drawn = model.loss(
            online, target, generator=torch.Generator().manual_seed(3), deterministic_fraction=frac
        )
        draws = model.draw_loss((4, 5, 20, model.codec.latent_dim), torch.Generator().manual_seed(3), frac)
        assert torch.equal(model.loss(online, target, draws=draws), drawn)
    # with a per-scene loss, the two halves' losses on their rows average to the whole batch's
    torch.manual_seed(0)
    summed = MapDiffusion(
        MapDiffusionConfig(
            codec=cartesian(),
            denoiser=DenoiserConfig(hidden_dim=32, depth=1),
            t_trunc=20,
            loss_reduction="sum",
        )
    )
    whole = summed.loss(online, target, draws=draws)
    halves = [summed.loss(online[r::2], target[r::2], draws=draws.rows(slice(r, None, 2))) for r in (0, 1)]
    torch.testing.assert_close((halves[0] + halves[1]) / 2, whole)
    assert not torch.equal(halves[0], halves[1])
    with pytest.raises(ValueError, match="draws must hold"):
        model.loss(online[:3], target[:3], draws=draws)
