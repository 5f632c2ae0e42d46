"""The spread calibrator: its features, its fit, and that in ``refine`` it changes the spread alone."""

import numpy as np
import pytest
import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, TrustConfig, cartesian
from mapdiffusion.bench.map_report import spearman
from mapdiffusion.denoisers.trust import REFINED
from mapdiffusion.export import RefineProgram
from mapdiffusion.spread_calibration import (
    NUM_FEATURES,
    SpreadCalibrator,
    calibration_features,
    fit_spread_calibrator,
)


def _maps(seed=0, b=3, n=4, p=10):
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(0.0, 1.0, (b, n, p, 2)), axis=2) + rng.uniform(-10, 10, (b, n, 1, 2))
    return torch.tensor(x, dtype=torch.float32)


def _model(calibrator=True, seed=0):
    torch.manual_seed(seed)
    trust = TrustConfig(
        hidden_dim=16, smoothing=1.0, scene_gate=True, end_stage=True, spread_calibrator=calibrator
    )
    return MapDiffusion(
        MapDiffusionConfig(
            codec=cartesian(),
            denoiser=DenoiserConfig(kind="transformer", hidden_dim=32, depth=1, num_classes=3),
            t_trunc=20,
            trust=trust,
        )
    )


def test_the_features_read_each_point_of_each_element():
    x = _maps()
    head = torch.full(x.shape[:3], 0.5)
    stage = torch.zeros(x.shape[:3])
    stage[0, 1] = 0.2
    moves = torch.zeros(3, 4, 2)
    moves[0, 1] = torch.tensor([1.0, -2.0])
    choice = torch.zeros(3, 4, dtype=torch.long)
    choice[1, 2] = REFINED
    cls = torch.tensor([[0, 1, 2, 3]] * 3)
    f = calibration_features(x, head, stage, moves, torch.tensor([0.1, 0.9, 0.5]), choice, cls)
    assert f.shape == (3, 4, 10, NUM_FEATURES) and torch.isfinite(f).all()
    torch.testing.assert_close(f[..., 0], torch.log(head + 1e-3))
    assert f[0, 1, :, 2].eq(1).all() and f[..., 2].sum() == 10  # moved: that element alone
    torch.testing.assert_close(f[0, 0, :, 4], torch.linspace(0, 1, 10))  # share of the way along
    torch.testing.assert_close(f[0, 1, 0, 8], torch.log1p(torch.tensor(1.0)))  # the move, at its end
    torch.testing.assert_close(f[0, 1, -1, 8], torch.log1p(torch.tensor(2.0)))
    torch.testing.assert_close(f[..., 10], x.norm(dim=-1))
    assert f[1, :, :, 11].eq(0.9).all()
    assert f[2, 3, 0, 12 + 3] == 1 and f[2, 3, 0, 12:16].sum() == 1  # class one-hot
    assert f[1, 2, 0, 16 + REFINED] == 1 and f[1, 2, 0, 16:].sum() == 1  # choice one-hot
    # absent stage, moves and gate read as 0; the same points give the same features in any order
    bare = calibration_features(x, head, None, None, None, choice, cls)
    assert bare[..., [2, 3, 6, 7, 8, 11]].eq(0).all()
    perm = torch.tensor([2, 0, 3, 1])
    shuffled = calibration_features(
        x[:, perm], head[:, perm], stage[:, perm], moves[:, perm], None, choice[:, perm]
    )
    torch.testing.assert_close(shuffled, calibration_features(x, head, stage, moves, None, choice)[:, perm])


def test_a_fitted_calibrator_ranks_and_scales_the_error_it_was_shown():
    gen = torch.Generator().manual_seed(0)
    features = torch.randn(20000, NUM_FEATURES, generator=gen)
    sigma = torch.exp(0.8 * features[:, 5] - 0.5 * features[:, 9])
    errors = sigma * torch.randn(20000, 2, generator=gen).norm(dim=-1) / 2**0.5  # RMS error sigma
    cal = SpreadCalibrator()
    assert not bool(cal.fitted)
    fit_spread_calibrator(cal, features, errors, steps=400, seed=0)
    assert bool(cal.fitted)
    fresh = torch.randn(5000, NUM_FEATURES, generator=gen)
    want = torch.exp(0.8 * fresh[:, 5] - 0.5 * fresh[:, 9])
    got = cal.spread(fresh).detach()
    assert spearman(got.numpy(), want.numpy()) > 0.95
    assert float((got / want).log().abs().median()) < 0.15  # the scale: an RMS error
    # the same seed, the same fit
    again = SpreadCalibrator()
    fit_spread_calibrator(again, features, errors, steps=400, seed=0)
    torch.testing.assert_close(again.spread(fresh), cal.spread(fresh))


def test_in_refine_a_calibrator_changes_the_spread_alone():
    online = _maps(1)
    plain, model = _model(False), _model(True)
    a, b = plain.refine(online), model.refine(online)
    # a fresh calibrator changes nothing; the features are there to fit it on
    assert torch.equal(a.refined, b.refined) and torch.equal(a.spread, b.spread)
    assert a.spread_features is None and b.spread_features.shape == (*online.shape[:3], NUM_FEATURES)
    point_mask = torch.ones(online.shape[:3], dtype=torch.bool)
    point_mask[0, 1, -3:] = False
    element_mask = torch.ones(online.shape[:2], dtype=torch.bool)
    element_mask[2, 3] = False
    kw = dict(point_mask=point_mask, element_mask=element_mask)
    before = model.refine(online, **kw)
    fit_spread_calibrator(
        model.spread_calibrator, before.spread_features.flatten(0, 2), torch.rand(3 * 4 * 10), steps=20
    )
    after = model.refine(online, **kw)
    assert torch.equal(after.refined, before.refined) and torch.equal(after.choice, before.choice)
    valid = point_mask & element_mask[..., None]
    assert (after.spread[valid] > 0).all() and after.spread[~valid].eq(0).all()
    assert not torch.equal(after.spread, before.spread)
    torch.testing.assert_close(
        after.spread[valid], model.spread_calibrator.spread(after.spread_features)[valid]
    )
    assert torch.equal(model.refine(online, spread_calibrator=False, **kw).spread, before.spread)


def test_a_fitted_calibrator_survives_save_and_load_and_is_not_exported_silently(tmp_path):
    model = _model()
    online = _maps(2)
    feats = model.refine(online).spread_features.flatten(0, 2)
    fit_spread_calibrator(model.spread_calibrator, feats, torch.rand(len(feats)), steps=20)
    model.save(tmp_path / "m.safetensors")
    loaded = MapDiffusion.load(tmp_path / "m.safetensors")
    assert loaded.config.trust.spread_calibrator and bool(loaded.spread_calibrator.fitted)
    torch.testing.assert_close(loaded.refine(online).spread, model.refine(online).spread)
    with pytest.raises(ValueError, match="spread calibrator"):
        RefineProgram(model)


def test_bad_calibrator_inputs_are_refused():
    cal = SpreadCalibrator()
    with pytest.raises(ValueError, match=rf"features must have shape \(S, {NUM_FEATURES}\)"):
        fit_spread_calibrator(cal, torch.zeros(5, 3), torch.zeros(5))
    with pytest.raises(ValueError, match=r"errors must have shape \(5,\)"):
        fit_spread_calibrator(cal, torch.zeros(5, NUM_FEATURES), torch.zeros(4))
    with pytest.raises(ValueError, match="at least one point"):
        fit_spread_calibrator(cal, torch.zeros(0, NUM_FEATURES), torch.zeros(0))
    with pytest.raises(ValueError, match="finite"):
        fit_spread_calibrator(cal, torch.zeros(5, NUM_FEATURES), torch.tensor([0, 1, float("nan"), 0, 0]))
    assert not bool(cal.fitted)
