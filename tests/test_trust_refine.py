"""The trust head inside ``MapDiffusion``: elements judged clean come back exactly, an oracle gate
reproduces the oracle refinement, and the head is trained without changing the denoiser."""

import dataclasses

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, TrustConfig, cartesian
from mapdiffusion.denoisers.trust import ONLINE, REFINED, SMOOTHED_ONLINE, SMOOTHED_REFINED, TrustHead
from mapdiffusion.smoothing import length_lambda, whittaker_smooth


def _model(kind="transformer", randomise=True, trust=True, seed=0, smoothing=0.0, unit="length"):
    torch.manual_seed(seed)
    model = MapDiffusion(
        MapDiffusionConfig(
            codec=cartesian(),
            denoiser=DenoiserConfig(kind=kind, hidden_dim=32, depth=1, num_classes=3),
            t_trunc=20,
            trust=TrustConfig(hidden_dim=16, smoothing=smoothing, smoothing_unit=unit) if trust else None,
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


def _choose(model, candidate):
    """Make the head pick ``candidate`` for every element."""
    with torch.no_grad():
        model.trust.choice.weight.zero_()
        model.trust.choice.bias.fill_(0.0)
        model.trust.choice.bias[candidate] = 50.0


@pytest.mark.parametrize("kind", ["unet1d", "transformer"])
def test_a_fresh_model_with_a_trust_head_returns_its_input_bit_for_bit(kind):
    model = _model(kind, randomise=False)
    online = _map()
    for steps in (1, 4):
        out = model.refine(online, num_steps=steps)
        assert torch.equal(out.refined, online)
        assert out.trust.shape == (2, 4) and out.spread.shape == (2, 4, 20) and (out.spread > 0).all()


@pytest.mark.parametrize("start", ["deterministic", "noised"])
@pytest.mark.parametrize("steps", [1, 3])
def test_elements_the_head_does_not_trust_come_back_exactly(start, steps):
    model = _model()
    online = _map()
    _choose(model, ONLINE)
    gen = torch.Generator().manual_seed(0)
    out = model.refine(online, num_steps=steps, start=start, generator=gen)
    assert torch.equal(out.refined, online) and not out.refined_elements.any()
    sampled = model.sample(online, num_samples=3, generator=gen)
    assert torch.equal(sampled.mean, online) and (sampled.spread == 0).all()
    assert torch.equal(sampled.samples, online[None].expand_as(sampled.samples))
    _choose(model, REFINED)
    trusted = model.refine(online, num_steps=steps, start=start, generator=torch.Generator().manual_seed(0))
    plain = _model(trust=False)  # the same denoiser weights, no head
    plain.denoiser.load_state_dict(model.denoiser.state_dict())
    ref = plain.refine(online, num_steps=steps, start=start, generator=torch.Generator().manual_seed(0))
    assert trusted.refined_elements.all()
    torch.testing.assert_close(trusted.refined, ref.refined, rtol=0, atol=1e-5)
    assert not torch.equal(trusted.refined, online)


@settings(max_examples=25, deadline=None)
@given(
    keep=st.lists(st.booleans(), min_size=8, max_size=8),
    steps=st.integers(1, 4),
    start=st.sampled_from(["deterministic", "noised"]),
)
def test_an_oracle_gate_reproduces_the_oracle_refinement(keep, steps, start):
    model = _model(trust=False)
    online = _map()
    oracle = torch.tensor(keep).view(2, 4)
    gen = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    out = model.refine(online, num_steps=steps, start=start, generator=gen(), refine_elements=oracle)
    assert torch.equal(out.refined[~oracle], online[~oracle])  # judged clean: exact, every step count
    if steps == 1 and start == "deterministic":  # one step: every element saw the same input
        full = model.refine(online, num_steps=1)
        assert torch.equal(out.refined[oracle], full.refined[oracle])
    assert torch.equal(out.refined_elements, oracle)


def test_refine_elements_is_checked():
    model = _model(trust=False)
    with pytest.raises(ValueError, match=r"refine_elements must have shape \(B, N\) = \(2, 4\)"):
        model.refine(_map(), refine_elements=torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(TypeError, match="refine_elements must have dtype torch.bool"):
        model.refine(_map(), refine_elements=torch.ones(2, 4))


@pytest.mark.parametrize("kw", [{}, {"noise": False}, {"deterministic_fraction": 0.5}])
def test_the_trust_loss_never_reaches_the_denoiser(kw):
    online, target = _map(), _map(seed=1) * 0.05 + _map()
    grads = []
    for weight in (0.0, 1.0):
        model = _model()
        cls = torch.tensor([[0, 1, 2, 0], [2, 1, 0, 1]])
        model.loss(
            online,
            target,
            element_class=cls,
            generator=torch.Generator().manual_seed(0),
            trust_weight=weight,
            **kw,
        ).backward()
        grads.append([p.grad.clone() for p in model.denoiser.parameters()])
        head_grads = [p.grad for p in model.trust.parameters()]
        if weight:
            assert all(g is not None and g.abs().sum() > 0 for g in head_grads)
    for a, b in zip(*grads):
        assert torch.equal(a, b)


def _choice_bias_gradient(model, online, target):
    model.zero_grad()
    model.loss(online, target, generator=torch.Generator().manual_seed(0), noise=False).backward()
    return model.trust.choice.bias.grad


def test_the_gate_learns_to_leave_a_correct_map_and_to_apply_a_good_correction(monkeypatch):
    model = _model()
    online = _map()
    # a correct map and a denoiser that moves it: the head is pushed to return the online map
    grad = _choice_bias_gradient(model, online, online)
    assert grad[ONLINE] < 0 < grad[REFINED]
    # a wrong map and an oracle denoiser that returns the truth: the head is pushed to refine
    target = online + 0.5
    z_target = model.codec.encode(target)
    monkeypatch.setattr(model, "_x0_hat", lambda xs, t, *a, **k: z_target + 0 * xs)
    grad = _choice_bias_gradient(model, online, target)
    assert grad[REFINED] < 0 < grad[ONLINE]


def test_the_spread_is_pushed_toward_the_error():
    model = _model()
    online = _map()
    for offset, sign in ((30.0, -1), (0.0, 1)):  # far off: widen; exact and untouched: narrow
        _choose(model, ONLINE)  # returns the online map, so the error is the offset
        model.zero_grad()
        loss = model.loss(online, online + offset, noise=False)
        loss.backward()
        for layer in (model.trust.spread_out, model.trust.spread[-1]):  # returned, and auxiliary
            assert sign * float(layer.bias.grad) > 0


def test_tangent_term_sees_shape_not_a_rigid_offset():
    model = _model(randomise=False, trust=False)
    online = _map()
    shifted = online + torch.tensor([1.0, -2.0])
    kw = dict(noise=False)
    assert float(model.loss(online, shifted, tangent_weight=1.0, **kw)) == pytest.approx(
        float(model.loss(online, shifted, **kw)), rel=1e-6
    )
    rough = online + 0.5 * _map(seed=3) / 10
    assert float(model.loss(online, rough, tangent_weight=1.0, **kw)) > 1.5 * float(
        model.loss(online, rough, **kw)
    )
    with pytest.raises(ValueError, match="tangent_weight must be a finite number >= 0"):
        model.loss(online, tangent_weight=-1.0)


def test_smoothing_per_length_is_the_default_and_older_configs_keep_theirs():
    assert TrustConfig(smoothing=1.0).smoothing_unit == "length"
    cfg = _model(smoothing=1.0).config
    assert MapDiffusionConfig.from_dict(cfg.to_dict()).trust.smoothing_unit == "length"
    legacy = cfg.to_dict()
    del legacy["trust"]["spread_inputs"]  # written in session 13: per-metre λ, geometry, shared spread
    mid = MapDiffusionConfig.from_dict(legacy).trust
    assert (mid.smoothing_unit, mid.geometry, mid.spread_inputs) == ("length", True, "shared")
    del legacy["trust"]["smoothing_unit"], legacy["trust"]["geometry"]  # written before the options
    old = MapDiffusionConfig.from_dict(legacy)
    assert old.trust.smoothing_unit == "point" and old.trust.geometry is False
    assert old.trust.spread_inputs == "shared" and cfg.trust.spread_inputs == "invariant"
    # so the head has the input width its saved weights were written with
    widths = {
        g: MapDiffusion(dataclasses.replace(old, trust=TrustConfig(hidden_dim=16, geometry=g)))
        for g in (False, True)
    }
    latent = cfg.codec.latent_dim
    assert widths[False].trust.point[0].in_features == 4 * latent + 3
    assert widths[True].trust.point[0].in_features == 4 * latent + 5
    with pytest.raises(ValueError, match=r"smoothing_unit must be one of \('length', 'point'\), got 'metre'"):
        TrustConfig(smoothing=1.0, smoothing_unit="metre")
    with pytest.raises(
        ValueError, match=r"spread_inputs must be one of \('invariant', 'shared'\), got 'raw'"
    ):
        TrustConfig(spread_inputs="raw")


def _random_head(inputs: str) -> TrustHead:
    torch.manual_seed(0)
    head = TrustHead(TrustConfig(hidden_dim=16, smoothing=1.0, spread_inputs=inputs), 2, 3, 0.1, 3.0)
    with torch.no_grad():
        for p in head.parameters():
            p.normal_(0, 0.3)
    return head


@settings(max_examples=25, deadline=None)
@given(angle=st.floats(0.3, 6.0), mirror=st.booleans(), seed=st.integers(0, 10_000))
def test_the_invariant_spread_does_not_turn_with_the_map(angle, mirror, seed):
    """Turned about the ego (and mirrored), a map keeps its spread; the choice's features turn."""
    z, correction = _map(seed=seed) / 30, _map(seed=seed + 1) / 300
    element_mask = torch.tensor([[True, True, True, False], [True, True, False, False]])
    point_mask = torch.ones(2, 4, 20, dtype=torch.bool)
    point_mask[0, 1, 15:] = False
    cls = torch.tensor([[0, 1, 2, 0], [2, 2, 1, 0]])
    c, s = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
    turn = torch.stack([torch.stack([c, -s]), torch.stack([s, c])])
    if mirror:
        turn = turn @ torch.diag(torch.tensor([1.0, -1.0]))
    spreads = {}
    for inputs in ("invariant", "shared"):
        head = _random_head(inputs)
        a = head(z, correction, element_mask, point_mask, cls)[1]
        b = head(z @ turn.T, correction @ turn.T, element_mask, point_mask, cls)[1]
        spreads[inputs] = (a, b)
    torch.testing.assert_close(*spreads["invariant"], rtol=1e-4, atol=1e-5)
    assert not torch.allclose(*spreads["shared"], rtol=1e-4, atol=1e-5)  # the test can tell them apart


def test_the_invariant_spread_reads_the_element_geometry_and_its_class():
    head = _random_head("invariant")
    z = _map() / 30
    em, pm = torch.ones(2, 4, dtype=torch.bool), torch.ones(2, 4, 20, dtype=torch.bool)
    cls = torch.zeros(2, 4, dtype=torch.long)
    base = head(z, 0 * z, em, pm, cls)[1]
    for changed in (z * 1.5, z + 0.5):  # longer, farther
        assert not torch.allclose(head(changed, 0 * z, em, pm, cls)[1], base)
    assert not torch.allclose(head(z, 0 * z, em, pm, cls + 1)[1], base)
    torch.testing.assert_close(head(z, 0.2 * z, em, pm, cls)[1], base)  # whatever the correction


def test_checkpoint_round_trip_keeps_the_head(tmp_path):
    model = _model()
    with torch.no_grad():
        for p in model.trust.parameters():
            p.normal_(0, 0.1)
    model.save(tmp_path / "m.safetensors")
    loaded = MapDiffusion.load(tmp_path / "m.safetensors")
    assert loaded.config.trust == model.config.trust
    a, b = model.refine(_map()), loaded.refine(_map())
    assert torch.equal(a.refined, b.refined) and torch.equal(a.spread, b.spread)


@pytest.mark.parametrize("unit", ["length", "point"])
@pytest.mark.parametrize("start", ["deterministic", "noised"])
def test_smoothing_candidates_return_the_smoothed_online_map_or_refinement(start, unit):
    model = _model(smoothing=10.0, unit=unit)
    online = _map()
    pm = torch.ones(online.shape[:3], dtype=torch.bool)

    def smooth(x):  # the codec is Cartesian: its physical units are the map's metres
        return whittaker_smooth(x, pm, length_lambda(x, pm, 10.0) if unit == "length" else 10.0)

    gen = lambda: torch.Generator().manual_seed(2)  # noqa: E731
    _choose(model, SMOOTHED_ONLINE)
    out = model.refine(online, num_steps=2, start=start, generator=gen())
    assert out.refined_elements.all() and (out.choice == SMOOTHED_ONLINE).all()
    torch.testing.assert_close(out.refined, smooth(online), rtol=0, atol=1e-4)
    sampled = model.sample(online, num_samples=3, generator=gen())
    assert (sampled.spread == 0).all()
    torch.testing.assert_close(sampled.mean, out.refined, rtol=0, atol=1e-6)
    _choose(model, REFINED)
    plain = model.refine(online, num_steps=2, start=start, generator=gen()).refined
    _choose(model, SMOOTHED_REFINED)
    out = model.refine(online, num_steps=2, start=start, generator=gen())
    torch.testing.assert_close(out.refined, smooth(plain), rtol=0, atol=1e-4)


def test_the_head_learns_to_smooth_a_jittered_map_it_cannot_refine():
    model = _model(smoothing=10.0, randomise=False)  # the identity denoiser: refining changes nothing
    g = torch.Generator().manual_seed(0)
    line = torch.linspace(-20, 20, 20)
    clean = torch.stack([line, 0.1 * line], -1).expand(8, 6, 20, 2).contiguous()
    opt = torch.optim.Adam(model.trust.parameters(), lr=3e-3)
    for _ in range(60):
        jittered = clean + 0.5 * torch.randn(clean.shape, generator=g)
        opt.zero_grad()
        model.loss(jittered, clean, noise=False).backward()
        opt.step()
    jittered = clean + 0.5 * torch.randn(clean.shape, generator=g)
    out = model.refine(jittered)
    assert (out.choice == SMOOTHED_ONLINE).float().mean() > 0.9 or (
        out.choice == SMOOTHED_REFINED
    ).float().mean() > 0.9
    assert (out.refined - clean).norm(dim=-1).mean() < 0.6 * (jittered - clean).norm(dim=-1).mean()


def test_the_trust_loss_reuses_the_deterministic_start_of_the_pass_and_matches_a_separate_pass():
    model = _model()
    online, target = _map(), _map() + 0.3 * _map(seed=4) / 10

    def trust_part(**kw):
        with torch.no_grad():
            parts = [
                float(
                    model.loss(
                        online, target, generator=torch.Generator().manual_seed(0), trust_weight=w, **kw
                    )
                )
                for w in (0.0, 1.0)
            ]
        return parts[1] - parts[0]

    separate = trust_part()  # every scene noised: the head judges a separate no-grad pass
    reused = trust_part(noise=False)  # every scene at the deterministic start: judged in the pass
    mixed_all = trust_part(deterministic_fraction=1.0)
    assert separate == pytest.approx(reused, rel=1e-5) and reused == pytest.approx(mixed_all, rel=1e-5)


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_held_elements_are_shown_to_the_network_at_their_start_at_every_step(sampler, monkeypatch):
    model = _model(trust=False)
    online = _map()
    z = model.codec.encode(online)
    x_start = z + model.noise_scale() * torch.randn(z.shape, generator=torch.Generator().manual_seed(0))
    hold = torch.tensor([[True, False, True, False], [False, False, True, True]])
    masks = (torch.ones(2, 4, dtype=torch.bool), torch.ones(2, 4, 20, dtype=torch.bool), None, None, None)
    seen, x0_hat = [], model._x0_hat
    monkeypatch.setattr(model, "_x0_hat", lambda xs, t, *a: seen.append(xs) or x0_hat(xs, t, *a))
    with torch.no_grad():
        out = model._sample_latent(x_start, 4, sampler, 0.0, torch.Generator().manual_seed(1), masks, hold)
    assert len(seen) == 4
    for xs in seen:
        assert torch.equal(xs[~hold], x_start[~hold])
    if sampler == "ddim":  # deterministic: the walk itself never moves them
        for state in out.trajectory:
            assert torch.equal(state[~hold], x_start[~hold])
    assert not torch.equal(out.sample[hold], x_start[hold])
