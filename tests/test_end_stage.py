"""The end stage: moving ends, the oracle moves, its features, its fit, and what it does in ``refine``."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, TrustConfig, cartesian, polar
from mapdiffusion.denoisers.trust import ONLINE, REFINED, SMOOTHED_ONLINE
from mapdiffusion.end_stage import (
    MAX_CUT,
    NUM_FEATURES,
    EndStage,
    end_features,
    fit_end_stage,
    ideal_end_moves,
    movable,
    move_ends,
)
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
from mapdiffusion.export import RefineProgram


def _chain(gap: float, n: int = 4, y: float = 0.0, p: int = 10, length: float = 8.0):
    """``n`` collinear elements along x from -16 m, each ``length`` long, ``gap`` apart."""
    els, x = [], -16.0
    for _ in range(n):
        els.append(np.stack([np.linspace(x, x + length, p), np.full(p, y)], -1))
        x += length + gap
    return np.stack(els)


_polylines = st.integers(0, 2**31 - 1).map(
    lambda s: np.cumsum(np.random.default_rng(s).normal(0.0, 1.0, (2, 3, 7, 2)), axis=2)
)


@settings(max_examples=30, deadline=None)
@given(_polylines, st.integers(0, 2**31 - 1))
def test_an_element_with_no_move_comes_back_exactly_and_moved_ends_sit_on_the_end_tangents(pts, seed):
    x = torch.tensor(pts, dtype=torch.float32)
    moves = torch.tensor(np.random.default_rng(seed).uniform(0.0, 3.0, (2, 3, 2)), dtype=torch.float32)
    moves[0, 1] = 0.0
    out = move_ends(x, moves)
    assert torch.equal(out[0, 1], x[0, 1])
    assert torch.equal(move_ends(x, torch.zeros_like(moves)), x)
    # an extension continues along the end tangent by exactly the move
    head = (x[..., 0, :] - x[..., 1, :]) / (x[..., 0, :] - x[..., 1, :]).norm(dim=-1, keepdim=True)
    tail = (x[..., -1, :] - x[..., -2, :]) / (x[..., -1, :] - x[..., -2, :]).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(out[..., 0, :], x[..., 0, :] + moves[..., :1] * head, atol=1e-4, rtol=0)
    torch.testing.assert_close(out[..., -1, :], x[..., -1, :] + moves[..., 1:] * tail, atol=1e-4, rtol=0)


def test_moves_extend_along_the_tangent_and_cut_along_the_element_evenly_spaced():
    line = torch.stack([torch.linspace(0.0, 10.0, 11), torch.zeros(11)], -1)[None, None]
    out = move_ends(line, torch.tensor([[[2.0, -3.0]]]))
    torch.testing.assert_close(out[0, 0, :, 0], torch.linspace(-2.0, 7.0, 11))
    assert torch.equal(out[0, 0, :, 1], torch.zeros(11))
    cut = move_ends(line, torch.tensor([[[-100.0, 0.0]]]))  # at most MAX_CUT of the length
    assert float(cut[0, 0, 0, 0]) == pytest.approx(10.0 * MAX_CUT)


def test_the_ideal_moves_undo_a_simulated_truncation():
    """The oracle: moving a truncated map's ends by the moves the ground truth gives returns it."""
    rng = np.random.default_rng(3)
    angle = rng.uniform(0, 2 * np.pi, 6)
    start = rng.uniform(-8, 8, (6, 2))
    s = np.linspace(0.0, 1.0, 20)
    gt = np.stack(
        [start + np.outer(s * 10.0, [np.cos(a), np.sin(a)]) for a, start in zip(angle, start, strict=True)]
    )
    online, mask, _ = simulate_online_map(
        gt,
        np.ones(6, bool),
        OnlineErrorConfig(severity=2.0, false_positive_rate=0.0),
        rng=5,
        component="truncation",
    )
    x, target = torch.tensor(online[None], dtype=torch.float64), torch.tensor(gt[None])
    assert mask.all() and (x - target).norm(dim=-1).mean() > 0.3
    moves = ideal_end_moves(x, target)
    torch.testing.assert_close(move_ends(x, moves), target, atol=1e-6, rtol=0)
    torch.testing.assert_close(ideal_end_moves(target, target), torch.zeros(1, 6, 2, dtype=torch.float64))


def test_features_follow_the_elements_and_ignore_padding():
    pts = torch.tensor(np.concatenate([_chain(3.0, y=2.0), _chain(0.0, n=2, y=-4.0)]), dtype=torch.float32)[
        None
    ]
    mask = torch.ones(1, 6, dtype=torch.bool)
    cls = torch.tensor([[0, 1, 3, 3, 1, 0]])
    f, ok = end_features(pts, mask, cls)
    assert f.shape == (1, 6, 2, NUM_FEATURES) and ok.all()
    perm = torch.tensor([4, 2, 0, 5, 1, 3])
    fp, _ = end_features(pts[:, perm], mask[:, perm], cls[:, perm])
    torch.testing.assert_close(fp, f[:, perm])
    junk = torch.cat([pts, torch.full((1, 1, 10, 2), 7.0)], 1)  # a padded element
    fj, okj = end_features(
        junk, torch.cat([mask, torch.zeros(1, 1, dtype=torch.bool)], 1), torch.cat([cls, cls[:, :1]], 1)
    )
    torch.testing.assert_close(fj[:, :6], f)
    assert not okj[0, 6] and (fj[0, 6] == 0).all()


def test_rings_and_elements_with_a_padded_point_are_not_movable():
    ring = np.stack([np.cos(np.linspace(0, 2 * np.pi, 10)), np.sin(np.linspace(0, 2 * np.pi, 10))], -1)
    ring[-1] = ring[0]
    pts = torch.tensor(np.stack([_chain(0.0)[0], ring, _chain(0.0)[1]])[None], dtype=torch.float32)
    point_mask = torch.ones(1, 3, 10, dtype=torch.bool)
    point_mask[0, 2, -1] = False
    assert movable(pts, torch.ones(1, 3, dtype=torch.bool), point_mask).tolist() == [[True, False, False]]


def _gap_maps(rng, count):
    """Chains cut apart by a gap g (each inner end should move g / 2 towards its neighbour) or meeting."""
    maps, targets = [], []
    for _ in range(count):
        g = float(rng.choice([0.0, rng.uniform(1.0, 4.0)]))
        maps.append(_chain(g, n=3, y=rng.uniform(-10, 10)))
        t = np.zeros((3, 2))
        t[0, 1] = t[1, 0] = t[1, 1] = t[2, 0] = g / 2
        targets.append(t)
    return torch.tensor(np.stack(maps), dtype=torch.float32), torch.tensor(
        np.stack(targets), dtype=torch.float32
    )


def _fitted_stage(stage=None, steps=600):
    pts, targets = _gap_maps(np.random.default_rng(0), 200)
    stage = EndStage(hidden_dim=32, members=2) if stage is None else stage
    f, ok = stage.features(pts, torch.ones(200, 3, dtype=torch.bool))
    fit_end_stage(stage, f[ok].reshape(-1, NUM_FEATURES), targets[ok].reshape(-1), steps=steps)
    return stage


def test_an_unfitted_stage_moves_nothing_and_a_fitted_one_closes_the_gaps_it_was_shown():
    pts, targets = _gap_maps(np.random.default_rng(1), 40)
    mask = torch.ones(40, 3, dtype=torch.bool)
    assert (EndStage().moves(pts, mask) == 0).all()
    stage = _fitted_stage()
    moves, spread = stage.moves_and_spread(pts, mask)
    assert (moves - targets).abs().mean() < 0.25 < targets.abs().mean()
    assert (
        torch.equal(moves, stage.moves(pts, mask)) and (spread >= 0).all() and float(stage.spread_scale) > 0
    )
    # 68 % of the fitted ends' residuals lie within their spread
    f, ok = stage.features(
        *_gap_maps(np.random.default_rng(0), 200)[:1], torch.ones(200, 3, dtype=torch.bool)
    )
    _, fit_targets = _gap_maps(np.random.default_rng(0), 200)
    residual = (stage.moves_of(f) - fit_targets).abs()[ok]
    within = (residual <= stage.spread_scale * stage.residuals_of(f)[ok]).float().mean()
    assert float(within) == pytest.approx(0.6827, abs=0.01)


def _model(end_stage=True, seed=0):
    torch.manual_seed(seed)
    return MapDiffusion(
        MapDiffusionConfig(
            codec=cartesian(),
            denoiser=DenoiserConfig(kind="transformer", hidden_dim=32, depth=1, num_classes=3),
            t_trunc=20,
            trust=TrustConfig(hidden_dim=16, smoothing=1.0, scene_gate=True, end_stage=end_stage),
        )
    )


def _set(module, last_bias: float, spread_bias: float = 0.5):
    """A fitted gate or stage whose members answer a constant: zero weights, ``last_bias`` out (the
    stage's spread members ``spread_bias``)."""
    with torch.no_grad():
        groups = [(module.members, last_bias), (getattr(module, "spread_members", []), spread_bias)]
        for members, bias in groups:
            for member in members:
                for layer in member:
                    if isinstance(layer, torch.nn.Linear):
                        layer.weight.zero_()
                        layer.bias.zero_()
                member[-1].bias.fill_(bias)
    module.fitted.fill_(True)


def _prefer(model, candidate):
    with torch.no_grad():
        model.trust.choice.weight.zero_()
        model.trust.choice.bias.fill_(0.0)
        model.trust.choice.bias[candidate] = 50.0


def test_a_fresh_model_with_an_end_stage_refines_as_one_without():
    online = torch.tensor(np.stack([_chain(0.0, y=3.0), _chain(4.0, y=-2.0)]), dtype=torch.float32)
    a, b = _model(True), _model(False)
    for m in (a, b):
        _prefer(m, REFINED)
    ra, rb = a.refine(online), b.refine(online)
    assert torch.equal(ra.refined, rb.refined) and ra.end_moves is None
    _prefer(a, ONLINE)
    assert torch.equal(a.refine(online).refined, online)  # a fresh model returns its input bit for bit


def test_where_the_gate_opens_each_element_is_its_online_side_with_its_ends_moved():
    online = torch.tensor(np.stack([_chain(0.0, y=3.0), _chain(4.0, y=-2.0)]), dtype=torch.float32)
    model = _model()
    _prefer(model, REFINED)
    _set(model.end_stage, 1.0)  # every end: +1 m
    _set(model.scene_gate, 10.0)  # open on every map
    out = model.refine(online)
    torch.testing.assert_close(out.refined, move_ends(online, torch.ones(2, 4, 2)))  # the online side, moved
    assert torch.equal(out.end_moves, torch.ones(2, 4, 2)) and out.refined_elements.all()
    assert (out.choice == REFINED).all()  # the head's verdict is reported as it was
    w = torch.linspace(0.0, 1.0, 10)  # the stage's spread: 0.5 m residual at either end
    torch.testing.assert_close(out.spread, (0.5 * torch.sqrt((1 - w) ** 2 + w**2)).expand(2, 4, 10))
    _prefer(model, SMOOTHED_ONLINE)
    smooth = model.refine(online, end_stage=False).refined
    torch.testing.assert_close(model.refine(online).refined, move_ends(smooth, torch.ones(2, 4, 2)))
    _set(model.scene_gate, -10.0)  # closed: what the gate alone returns
    out = model.refine(online)
    assert torch.equal(out.refined, model.refine(online, end_stage=False).refined)
    assert (out.end_moves == 0).all()
    # the gate ignored: the stage moves every map; an oracle's elements are never moved
    assert torch.equal(model.refine(online, scene_gate=False).end_moves, torch.ones(2, 4, 2))
    hold = torch.zeros(2, 4, dtype=torch.bool)
    assert torch.equal(model.refine(online, refine_elements=hold, scene_gate=False).refined, online)


def test_rings_and_padded_points_keep_the_head_s_choice():
    ring = np.stack([np.cos(np.linspace(0, 2 * np.pi, 10)), np.sin(np.linspace(0, 2 * np.pi, 10))], -1)
    ring[-1] = ring[0]
    online = torch.tensor(np.stack([_chain(0.0)[0], ring, _chain(0.0)[1]])[None], dtype=torch.float32)
    point_mask = torch.ones(1, 3, 10, dtype=torch.bool)
    point_mask[0, 2, -1] = False
    model = _model()
    _prefer(model, ONLINE)
    _set(model.end_stage, 1.0)
    _set(model.scene_gate, 10.0)
    out = model.refine(online, point_mask=point_mask)
    assert out.refined_elements.tolist() == [[True, False, False]]
    assert torch.equal(out.refined[0, 1:], online[0, 1:])


def test_a_fitted_stage_survives_save_and_load_and_is_not_exported_silently(tmp_path):
    model = _model()
    _fitted_stage(model.end_stage, steps=50)
    model.save(tmp_path / "m.safetensors")
    loaded = MapDiffusion.load(tmp_path / "m.safetensors")
    pts, _ = _gap_maps(np.random.default_rng(2), 5)
    mask = torch.ones(5, 3, dtype=torch.bool)
    assert loaded.config.trust.end_stage and bool(loaded.end_stage.fitted)
    torch.testing.assert_close(loaded.end_stage.moves(pts, mask), model.end_stage.moves(pts, mask))
    with pytest.raises(ValueError, match="end stage"):
        RefineProgram(model)


def test_bad_end_stage_settings_and_inputs_are_refused():
    with pytest.raises(ValueError, match="needs scene_gate=True"):
        TrustConfig(end_stage=True)
    with pytest.raises(ValueError, match="cartesian codec"):
        MapDiffusion(
            MapDiffusionConfig(
                codec=polar(), denoiser=DenoiserConfig(), trust=TrustConfig(scene_gate=True, end_stage=True)
            )
        )
    pts = torch.zeros(2, 3, 5, 2)
    with pytest.raises(ValueError, match=r"moves must have shape \(B, N, 2\)"):
        move_ends(pts, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="points must have shape"):
        end_features(torch.zeros(2, 3, 5), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="element_class must have shape"):
        end_features(pts, torch.ones(2, 3, dtype=torch.bool), torch.zeros(2, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="finite"):
        end_features(torch.full((2, 3, 5, 2), float("nan")), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="online and target"):
        ideal_end_moves(pts, torch.zeros(2, 4, 5, 2))
    stage = EndStage()
    with pytest.raises(ValueError, match=rf"features must have shape \(S, {NUM_FEATURES}\)"):
        fit_end_stage(stage, torch.zeros(4, 3), torch.zeros(4))
    with pytest.raises(ValueError, match=r"moves must have shape \(4,\)"):
        fit_end_stage(stage, torch.zeros(4, NUM_FEATURES), torch.zeros(5))
    with pytest.raises(ValueError, match="finite"):
        fit_end_stage(stage, torch.zeros(4, NUM_FEATURES), torch.full((4,), float("inf")))
