"""The scene gate: its end-gap features, its fit, and what a closed gate does to ``refine``."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, TrustConfig, cartesian, polar
from mapdiffusion.denoisers.trust import ONLINE, REFINED, SMOOTHED_ONLINE
from mapdiffusion.export import RefineProgram
from mapdiffusion.scene_gate import GAP_BINS, NUM_FEATURES, SceneGate, end_gap_features, fit_scene_gate


def _chain(gap: float, n: int = 4, y: float = 0.0, p: int = 10, length: float = 8.0):
    """``n`` collinear elements along x from -16 m, each ``length`` long, ``gap`` apart."""
    els, x = [], -16.0
    for _ in range(n):
        els.append(np.stack([np.linspace(x, x + length, p), np.full(p, y)], -1))
        x += length + gap
    return np.stack(els)


def _brute_force(points, element_mask, point_mask, crop=((-30, 30), (-15, 15)), border=1.0):
    """The features, one map at a time, written out with numpy."""
    out = []
    for pts, em, pm in zip(points, element_mask, point_mask, strict=True):
        els = [pts[i][pm[i]] for i in range(len(pts)) if em[i] and pm[i].any()]
        if len(els) < 2:
            out.append(np.zeros(NUM_FEATURES))
            continue
        # each end: its element, the point, the next point inward (None for a one-point element)
        ends = [
            (k, e[j], e[i] if len(e) > 1 else None) for k, e in enumerate(els) for j, i in ((0, 1), (-1, -2))
        ]
        keep = [
            (k, q, inner)
            for k, q, inner in ends
            if min(q[0] - crop[0][0], crop[0][1] - q[0], q[1] - crop[1][0], crop[1][1] - q[1]) >= border
        ]
        if not keep:
            out.append(np.zeros(NUM_FEATURES))
            continue
        gaps, across, ahead, behind = [], [], 0, 0
        for k, q, inner in keep:
            v = min((r - q for j, r, _ in ends if j != k), key=np.linalg.norm)
            gaps.append(min(np.linalg.norm(v), 1e3))
            if inner is None:
                across.append(np.linalg.norm(v))
                continue
            t = (q - inner) / np.linalg.norm(q - inner)
            along, side = v @ t, abs(v[0] * t[1] - v[1] * t[0])
            across.append(side)
            far = np.linalg.norm(v) >= 0.25
            ahead, behind = ahead + (far and along > side), behind + (far and -along > side)
        touch = [
            min(np.linalg.norm(e - q, axis=-1).min() for j, e in enumerate(els) if j != k) < 0.5
            for k, q, _ in keep
        ]
        hist = np.histogram(gaps, [0.0, *GAP_BINS, np.inf])[0] / len(keep)
        med = np.median(np.minimum(gaps, 50.0))
        side = np.histogram(across, [0.0, *GAP_BINS, np.inf])[0] / len(keep)
        scalars = [np.mean(touch), np.log1p(len(keep)), med]
        out.append(np.concatenate([hist, scalars, side, [ahead / len(keep), behind / len(keep)]]))
    return np.stack(out)


def test_features_read_the_gaps_between_ends():
    meet, cut = _chain(0.0), _chain(3.0)
    pts = torch.tensor(np.stack([meet, cut]), dtype=torch.float32)
    f = end_gap_features(pts, torch.ones(2, 4, dtype=torch.bool))
    # 4 elements, 8 ends, the first start (x = -16) and the last end inside the crop too
    assert f[0, 0] == pytest.approx(6 / 8)  # six ends meet another element's end
    assert f[0, len(GAP_BINS) + 1] == pytest.approx(6 / 8)  # and touch it
    assert f[1, 0] == 0 and f[1, 4] == pytest.approx(6 / 8)  # 3 m gaps: the [2, 4) m bin
    count, median = len(GAP_BINS) + 2, len(GAP_BINS) + 3
    assert f[0, count] == pytest.approx(np.log1p(8)) and f[1, median] == pytest.approx(3.0)


def test_features_tell_a_gap_ahead_of_an_end_from_one_across_it():
    cut = _chain(3.0)  # each inner end's neighbour lies 3 m ahead along its tangent
    sideways = _chain(0.0)
    sideways[1::2, :, 1] += 1.5  # every other element moved 1.5 m across: ends meet side by side
    f = end_gap_features(
        torch.tensor(np.stack([cut, sideways]), dtype=torch.float32), torch.ones(2, 4, dtype=torch.bool)
    )
    side, (ahead, behind) = f[:, len(GAP_BINS) + 4 : -2], f[:, -2:].T
    width = len(GAP_BINS) + 1
    assert side.shape == (2, width) and f.shape[1] == 2 * width + 5
    assert side[0, 0] == pytest.approx(1.0)  # nothing across
    # the outer ends' nearest ends lie inward, behind them
    assert ahead[0] == pytest.approx(6 / 8) and behind[0] == pytest.approx(2 / 8)
    assert side[1, 3] == pytest.approx(1.0)  # every nearest end 1.5 m across: the [1, 2) m bin
    assert ahead[1] == 0 and behind[1] == pytest.approx(2 / 8)


def test_ends_on_the_crop_border_are_not_read():
    pts = torch.tensor(_chain(3.0, n=2, length=13.0), dtype=torch.float32)[None]  # from x = -16 to 13
    narrow = end_gap_features(pts, torch.ones(1, 2, dtype=torch.bool), crop=((-16.5, 13.5), (-15, 15)))
    assert narrow[0, len(GAP_BINS) + 2] == pytest.approx(
        np.log1p(2)
    )  # the two outer ends lie within 1 m of the edge


def test_a_map_of_one_element_has_zero_features():
    pts = torch.tensor(_chain(0.0, n=2), dtype=torch.float32)[None]
    mask = torch.tensor([[True, False]])
    assert (end_gap_features(pts, mask) == 0).all()
    assert end_gap_features(torch.zeros(2, 0, 5, 2), torch.zeros(2, 0, dtype=torch.bool)).shape == (
        2,
        NUM_FEATURES,
    )


def test_features_match_a_brute_force_count():
    rng = np.random.default_rng(0)
    points = rng.uniform(-32, 32, (6, 7, 5, 2)).astype(np.float32) * np.array([1.0, 0.5], np.float32)
    element_mask = rng.random((6, 7)) > 0.2
    point_mask = rng.random((6, 7, 5)) > 0.2
    point_mask[0] = True
    point_mask[1] = np.arange(5) == 2  # one-point elements: no tangent
    point_mask[2] = np.isin(np.arange(5), (1, 3))  # two points: the tangent runs from one to the other
    element_mask[1:3] = True
    got = end_gap_features(torch.tensor(points), torch.tensor(element_mask), torch.tensor(point_mask))
    np.testing.assert_allclose(got.numpy(), _brute_force(points, element_mask, point_mask), atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**16), n=st.integers(2, 8))
def test_features_do_not_depend_on_the_order_of_elements(seed, n):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(1, n, 6, 2, generator=g) * 10
    mask = torch.rand(1, n, generator=g) > 0.2
    order = torch.randperm(n, generator=g)
    torch.testing.assert_close(end_gap_features(pts, mask), end_gap_features(pts[:, order], mask[:, order]))


def _fitted_gate(gate=None):
    """``gate`` (a new two-member one when None) fitted on chains whose ends meet or are cut apart."""
    rng = np.random.default_rng(1)
    maps = [_chain(0.0, y=y) for y in rng.uniform(-10, 10, 40)] + [
        _chain(g, y=y) for g, y in zip(rng.uniform(2.5, 6.0, 40), rng.uniform(-10, 10, 40), strict=True)
    ]
    pts = torch.tensor(np.stack(maps) + rng.normal(0, 0.05, (80, 4, 10, 2)), dtype=torch.float32)
    labels = torch.arange(80) >= 40
    gate = SceneGate(members=2) if gate is None else gate
    feats = gate.features(pts, torch.ones(80, 4, dtype=torch.bool))
    fit_scene_gate(gate, feats, labels, steps=300)
    return gate


def test_an_unfitted_gate_is_open_and_a_fitted_one_tells_cut_maps_from_whole_ones():
    pts = torch.tensor(np.stack([_chain(0.0, y=3.0), _chain(4.0, y=-2.0)]), dtype=torch.float32)
    mask = torch.ones(2, 4, dtype=torch.bool)
    assert SceneGate().is_open(pts, mask).all()
    assert _fitted_gate().is_open(pts, mask).tolist() == [False, True]


def _model(scene_gate=True, seed=0):
    torch.manual_seed(seed)
    return MapDiffusion(
        MapDiffusionConfig(
            codec=cartesian(),
            denoiser=DenoiserConfig(kind="transformer", hidden_dim=32, depth=1, num_classes=3),
            t_trunc=20,
            trust=TrustConfig(hidden_dim=16, smoothing=1.0, scene_gate=scene_gate),
        )
    )


def _prefer(model, candidate):
    with torch.no_grad():
        model.trust.choice.weight.zero_()
        model.trust.choice.bias.fill_(0.0)
        model.trust.choice.bias[candidate] = 50.0


def test_an_unfitted_gate_changes_nothing():
    online = torch.tensor(np.stack([_chain(0.0, y=3.0), _chain(4.0, y=-2.0)]), dtype=torch.float32)
    with_gate, without = _model(True), _model(False)
    for m in (with_gate, without):
        _prefer(m, REFINED)
    a, b = with_gate.refine(online), without.refine(online)
    assert torch.equal(a.refined, b.refined) and torch.equal(a.choice, b.choice)


def test_a_closed_gate_keeps_the_online_side_of_the_choice():
    online = torch.tensor(np.stack([_chain(0.0, y=3.0), _chain(4.0, y=-2.0)]), dtype=torch.float32)
    model = _model()
    _fitted_gate(model.scene_gate)
    _prefer(model, REFINED)
    out = model.refine(online)
    assert (out.choice[0] == ONLINE).all() and torch.equal(out.refined[0], online[0])  # closed: as it came
    assert (out.choice[1] == REFINED).all()  # open: the head's verdict
    assert (model.refine(online, scene_gate=False).choice == REFINED).all()
    with torch.no_grad():
        model.trust.choice.bias[SMOOTHED_ONLINE] = 60.0
    assert (model.refine(online).choice[0] == SMOOTHED_ONLINE).all()


def test_a_fitted_gate_survives_save_and_load(tmp_path):
    model = _model()
    gate = _fitted_gate(model.scene_gate)
    model.save(tmp_path / "m.safetensors")
    loaded = MapDiffusion.load(tmp_path / "m.safetensors")
    assert loaded.config.trust.gate_crop == ((-30.0, 30.0), (-15.0, 15.0))
    online = torch.tensor(np.stack([_chain(0.0, y=3.0), _chain(4.0, y=-2.0)]), dtype=torch.float32)
    mask = torch.ones(2, 4, dtype=torch.bool)
    assert loaded.scene_gate.is_open(online, mask).tolist() == [False, True]
    torch.testing.assert_close(loaded.scene_gate.probability(online, mask), gate.probability(online, mask))


def test_the_gate_reads_the_crop_the_error_simulator_uses():
    from mapdiffusion.evaluation import DEFAULT_CROP

    assert TrustConfig().gate_crop == DEFAULT_CROP and SceneGate().crop == DEFAULT_CROP


def test_bad_gate_settings_and_labels_are_refused():
    with pytest.raises(ValueError, match="cartesian codec"):
        MapDiffusion(
            MapDiffusionConfig(codec=polar(), denoiser=DenoiserConfig(), trust=TrustConfig(scene_gate=True))
        )
    with pytest.raises(ValueError, match="gate_threshold"):
        TrustConfig(scene_gate=True, gate_threshold=1.0)
    with pytest.raises(ValueError, match="gate_crop"):
        TrustConfig(scene_gate=True, gate_crop=((0.0, -1.0), (0.0, 1.0)))
    gate = SceneGate()
    with pytest.raises(ValueError, match="both truncated and untruncated"):
        fit_scene_gate(gate, torch.zeros(4, NUM_FEATURES), torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match=rf"features must have shape \(S, {NUM_FEATURES}\)"):
        fit_scene_gate(gate, torch.zeros(4, 3), torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="points must have shape"):
        end_gap_features(torch.zeros(2, 3, 4), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="element_mask must have shape"):
        end_gap_features(torch.zeros(2, 3, 4, 2), torch.ones(2, 4, dtype=torch.bool))


def test_a_model_with_a_fitted_gate_is_not_exported_silently_without_it():
    model = _model()
    RefineProgram(model)  # unfitted: the export computes what refine does
    model.scene_gate.fitted.fill_(True)
    with pytest.raises(ValueError, match="scene gate"):
        RefineProgram(model)
