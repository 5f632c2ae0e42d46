import copy
import dataclasses
import functools
import math

import numpy as np
import pytest
import torch

from mapdiffusion.bench import kept_models, map_bench
from mapdiffusion.bench import map_methods as mm
from mapdiffusion.bench.map_bench import METHODS, BenchConfig
from mapdiffusion.bench.map_data import AGENT_DIM, HISTORY_STEPS, PatchSet
from mapdiffusion.bench.map_methods import _rotate
from mapdiffusion.cli import build_parser
from mapdiffusion.scene_gate import NUM_FEATURES
from mapdiffusion.synthetic import synthetic_batch


def test_rotation_turns_maps_and_agent_histories_together_and_keeps_the_flags():
    g = torch.Generator().manual_seed(0)
    gt, online = torch.randn(2, 3, 5, 2, generator=g), torch.randn(2, 3, 5, 2, generator=g)
    agents = torch.randn(2, 4, AGENT_DIM, generator=g)
    gt_r, on_r, ag_r = _rotate(gt, online, agents, math.pi / 2)
    torch.testing.assert_close(gt_r, torch.stack([-gt[..., 1], gt[..., 0]], -1))
    torch.testing.assert_close(on_r, torch.stack([-online[..., 1], online[..., 0]], -1))
    hist, hist_r = (a[..., :-1].reshape(2, 4, HISTORY_STEPS, 3) for a in (agents, ag_r))
    torch.testing.assert_close(hist_r[..., :2], torch.stack([-hist[..., 1], hist[..., 0]], -1))
    torch.testing.assert_close(hist_r[..., 2], hist[..., 2])  # validity flags
    torch.testing.assert_close(ag_r[..., -1], agents[..., -1])  # vehicle flag


def _patches_with_agents():
    batch = synthetic_batch(3, seed=0)
    rng = np.random.default_rng(0)
    agents = np.zeros((3, 2, AGENT_DIM), np.float32)
    hist = agents[..., :-1].reshape(3, 2, HISTORY_STEPS, 3)
    hist[..., 0] = np.linspace(-1, 1, HISTORY_STEPS)  # x / AGENT_SCALE along the patch
    hist[..., 1] = rng.uniform(-0.5, 0.5, (3, 2, 1))
    hist[..., 2] = 1.0
    agents[..., :-1] = hist.reshape(3, 2, -1)
    agents[:, 0, -1] = 1.0  # agent 0 is a vehicle, agent 1 a pedestrian
    mask = np.ones((3, 2), bool)
    patches = PatchSet(
        batch.points.astype(np.float32),
        batch.element_mask,
        np.where(batch.element_mask, batch.classes, 0),
        agents,
        mask,
        np.array(["s"] * 3),
    )
    return patches


def _shifted(patches, agent, dy):
    agents = patches.agents.copy()
    agents[:, agent, 1 : 3 * HISTORY_STEPS : 3] += dy
    return dataclasses.replace(patches, agents=agents)


def test_a_tracks_refiner_reads_the_vehicles_tracks_and_only_theirs():
    patches = _patches_with_agents()
    method = mm.LearnedMethod("t", "transformer", neighbours=4, tracks=True)
    torch.manual_seed(0)
    model = mm.build_model(method, 5, 16, 1)
    with torch.no_grad():
        for p in model.parameters():
            if p.abs().max() == 0:
                p.normal_(0, 0.05)
    args = (patches.gt + 0.3, patches.mask, patches.classes, "deterministic", 1)
    base = mm.refine_set(model, method, patches, *args)
    vehicle_moved = mm.refine_set(model, method, _shifted(patches, 0, 0.1), *args)
    pedestrian_moved = mm.refine_set(model, method, _shifted(patches, 1, 0.1), *args)
    assert not np.allclose(vehicle_moved, base)
    np.testing.assert_array_equal(pedestrian_moved, base)


def test_the_quality_run_trains_a_neighbour_refiner_longer_and_excludes_quick():
    default, quality = BenchConfig(), BenchConfig.quality()
    assert default.methods == METHODS and all(m.neighbours == 0 for m in default.methods)
    assert [m.neighbours for m in quality.methods] == [8]
    assert quality.train_steps == quality.ablation_steps > default.train_steps
    assert quality.num_draws > default.num_draws
    args = build_parser().parse_args(["bench-map", "--data", "d", "--out", "o", "--quick", "--quality"])
    with pytest.raises(SystemExit, match="exclusive"):
        map_bench.main(args)


@pytest.mark.parametrize("steps", [3, 20])
def test_short_schedules_train(steps):
    patches = _patches_with_agents()
    method = mm.LearnedMethod("t", "transformer")
    model = mm.build_model(method, 5, 16, 1)
    online, joint = patches.gt + 0.3, patches.mask
    losses = mm.train_model(model, method, patches, online, joint, steps=steps, batch_size=2)
    assert len(losses) == steps and np.isfinite(losses).all()


def test_train_model_names_a_too_short_schedule():
    method = mm.LearnedMethod("t", "transformer")
    with pytest.raises(ValueError, match="steps must be >= 3"):
        mm.train_model(None, method, None, None, None, steps=2)


def test_smoothing_is_chosen_by_point_and_segment_error_on_training_maps():
    s = np.linspace(-20, 20, 20)
    gt = np.stack([s, 0.05 * s], -1)[None, None].repeat(4, 1).astype(np.float32)
    joint = np.ones((1, 4), bool)
    assert mm.choose_smoothing(gt, gt, joint) == min(mm.SMOOTHING_GRID)  # a clean map: the least
    jittered = gt + np.random.default_rng(0).normal(0, 0.5, gt.shape).astype(np.float32)
    assert mm.choose_smoothing(jittered, gt, joint) >= 3.0


def test_a_trust_method_trains_and_reports_its_spread_and_choices():
    patches = _patches_with_agents()
    method = mm.LearnedMethod("t", "unet1d", trust=True)
    model = mm.build_model(method, 5, 16, 1, smoothing=3.0)
    assert model.config.trust.smoothing == 3.0 and model.config.trust.num_candidates == 4
    online, joint = patches.gt + 0.3, patches.mask
    mm.train_model(model, method, patches, online, joint, steps=5, batch_size=2)
    choices: list = []
    out, spread = mm.refine_set(
        model,
        method,
        patches,
        online,
        joint,
        patches.classes,
        "deterministic",
        1,
        with_spread=True,
        choices=choices,
    )
    assert len(choices) == joint.sum() and set(choices) <= {0, 1, 2, 3}
    assert (spread[joint] > 0).all() and (spread[~joint] == 0).all()
    unchanged = np.array(choices) == 0
    np.testing.assert_array_equal(out[joint][unchanged], online[joint][unchanged])


def test_the_spread_stage_moves_the_spread_toward_the_error_and_nothing_else():
    patches = _patches_with_agents()
    method = mm.LearnedMethod("t", "unet1d", trust=True)
    torch.manual_seed(0)  # the model's start; without it the test read whatever the tests before left
    model = mm.build_model(method, 5, 16, 1, smoothing=3.0)
    online, joint = patches.gt + 0.3, patches.mask
    mm.train_model(model, method, patches, online, joint, steps=5, batch_size=2)
    frozen = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("trust.spread")}
    flags = {k: p.requires_grad for k, p in model.named_parameters()}

    def refined():
        return mm.refine_set(
            model, method, patches, online, joint, patches.classes, "deterministic", 1, with_spread=True
        )

    before, spread_before = refined()
    mm.fit_spread(model, method, patches, online, joint, steps=60, batch_size=3, lr=1e-2)
    after, spread_after = refined()
    np.testing.assert_array_equal(after, before)  # the choices and the refinement do not move
    for k, v in model.state_dict().items():
        if k in frozen:
            assert torch.equal(v, frozen[k]), k
    assert {k: p.requires_grad for k, p in model.named_parameters()} == flags
    rms = np.sqrt((np.linalg.norm(after - patches.gt, axis=-1)[joint] ** 2).mean())
    gap = lambda spread: abs(math.log(np.sqrt((spread[joint] ** 2).mean()) / rms))  # noqa: E731
    assert gap(spread_after) < 0.7 * gap(spread_before)  # 0.003-0.63 of it over starts 0-5
    with pytest.raises(ValueError, match="fit_spread needs a model with a trust head; p has none"):
        plain = mm.LearnedMethod("p", "unet1d")
        mm.fit_spread(mm.build_model(plain, 5, 16, 1), plain, patches, online, joint, steps=5)


def test_evaluate_reports_the_movement_of_a_correct_map_and_spread_coverage():
    patches = _patches_with_agents()
    plain, trust = mm.LearnedMethod("u", "unet1d"), mm.LearnedMethod("t", "unet1d", trust=True)
    models = {m: mm.build_model(m, 5, 16, 1, smoothing=3.0) for m in (plain, trust)}
    with torch.no_grad():  # a plain refiner that moves every map
        for p in models[plain].denoiser.parameters():
            if p.abs().max() == 0:
                p.normal_(0, 0.05)
    rows = map_bench.evaluate("test", patches, models, {}, 5, BenchConfig.quick(), seed=0)
    clean = {
        r["method"]: r for r in rows if r["severity"] == 0 and "spearman" not in r and r["steps"] in (None, 1)
    }
    assert clean["identity"]["moved_clean_m"] == 0.0
    assert clean["u"]["moved_clean_m"] > 0.01
    assert all("moved_clean_m" not in r for r in rows if r["severity"] != 0)
    spreads = {r["method"]: r for r in rows if "spearman" in r}
    assert set(spreads) == {"u:spread", "t:spread"} and spreads["t:spread"]["start"] == "deterministic"
    for r in spreads.values():
        assert 0.0 <= r["coverage_1sigma"] <= r["coverage_2sigma"] <= 1.0


def test_the_spread_stage_runs_for_the_refiners_with_a_spread_row_and_not_for_the_twin(monkeypatch):
    fitted = []
    monkeypatch.setattr(mm, "fit_spread", lambda model, method, *a, **k: fitted.append(method.name))
    cfg = BenchConfig.quick()
    for method in (
        mm.LearnedMethod("t", "unet1d", trust=True),
        mm.LearnedMethod("t:regression", "unet1d", trust=True, regression=True),
        mm.LearnedMethod("u", "unet1d"),
    ):
        map_bench._spread_stage(None, method, None, None, None, cfg, None)
    map_bench._spread_stage(
        None,
        mm.LearnedMethod("t", "unet1d", trust=True),
        None,
        None,
        None,
        dataclasses.replace(cfg, spread_steps=0),
        None,
    )
    assert fitted == ["t"]


def test_the_gate_is_fitted_on_labelled_draws_and_refine_set_applies_it_only_when_asked():
    patches = _patches_with_agents()
    feats, truncated = mm.gate_training_set(patches, num_draws=8, seed=0)
    assert (
        feats.shape == (24, NUM_FEATURES)
        and truncated.shape == (24,)
        and truncated.any()
        and not truncated.all()
    )
    gated = mm.LearnedMethod("t+gate", "unet1d", trust=True, scene_gate=True)
    model = mm.build_model(gated, 5, 16, 1, smoothing=3.0)
    assert model.scene_gate is not None and not bool(model.scene_gate.fitted)
    mm.fit_gate(model, (feats, truncated))
    assert bool(model.scene_gate.fitted)
    with torch.no_grad():  # a head that refines everything
        model.trust.choice.weight.zero_()
        model.trust.choice.bias.fill_(0.0)
        model.trust.choice.bias[1] = 50.0
        for p in model.denoiser.parameters():
            if p.abs().max() == 0:
                p.normal_(0, 0.05)
    model.scene_gate.threshold = 1.0 - 1e-9  # closed on every map
    online = patches.gt + 0.3
    args = (patches, online, patches.mask, patches.classes, "deterministic", 1)
    np.testing.assert_array_equal(mm.refine_set(model, gated, *args), online)
    assert not np.allclose(mm.refine_set(model, map_bench._without_gate(gated), *args), online)
    assert map_bench._without_gate(gated).name == "t" and not map_bench._without_gate(gated).scene_gate
    # the gate-off view is scored at the default setting only; the gated refiner on the whole grid
    assert map_bench._learned_settings(map_bench._without_gate(gated), 5, "all") == [("deterministic", 1)]
    assert len(map_bench._learned_settings(gated, 5, "all")) == 6


def test_the_end_stage_is_fitted_on_the_gate_s_maps_and_the_quality_run_scores_its_views():
    from mapdiffusion.end_stage import NUM_FEATURES

    patches = _patches_with_agents()
    sets = mm.fit_sets(patches, num_draws=4, seed=0, ends=True)
    feats, truncated = mm.gate_training_set(patches, num_draws=4, seed=0)
    assert torch.equal(sets.gate_features, feats) and torch.equal(sets.truncated, truncated)  # the same maps
    assert sets.end_features.shape == (len(sets.end_moves), NUM_FEATURES) and len(sets.end_moves) > 0
    method = mm.LearnedMethod("t+gate+ends", "unet1d", trust=True, scene_gate=True, end_stage=True)
    model = mm.build_model(method, 5, 16, 1, smoothing=3.0)
    with pytest.raises(ValueError, match="ends=True"):
        mm.fit_gate(model, (feats, truncated))
    mm.fit_gate(model, sets)
    assert bool(model.scene_gate.fitted) and bool(model.end_stage.fitted)
    # the gate learns where the fitted stage mends the map, not where it is truncated
    from mapdiffusion.scene_gate import fit_scene_gate

    labels = mm.stage_gain_labels(model.end_stage, sets)
    assert labels.shape == sets.truncated.shape and labels.any() and not labels.all()
    by_hand = copy.deepcopy(model.scene_gate)
    fit_scene_gate(by_hand, sets.gate_features, labels, seed=0)
    for name, value in by_hand.state_dict().items():
        torch.testing.assert_close(model.scene_gate.state_dict()[name], value)
    online = patches.gt + 0.3
    args = (patches, online, patches.mask, patches.classes, "deterministic", 1)
    no_ends = map_bench._without_ends(method)
    assert no_ends.name == "t+gate" and no_ends.scene_gate and not no_ends.end_stage and no_ends.view
    no_gate = map_bench._without_gate(method)
    assert no_gate.name == "t" and not no_gate.scene_gate and not no_gate.end_stage
    twin_view = map_bench._without_gate(
        dataclasses.replace(method, name="t+gate+ends:regression", regression=True)
    )
    assert twin_view.name == "t:regression" and twin_view.regression and not twin_view.scene_gate
    assert not twin_view.end_stage and twin_view.view and not map_bench._scores_spread(twin_view)
    model.scene_gate.threshold = 1e-9  # open on every map: the stage moves ends
    assert not np.array_equal(mm.refine_set(model, method, *args), mm.refine_set(model, no_ends, *args))


def test_the_regression_twin_takes_the_gate_and_end_stage_fitted_for_its_diffusion_model(monkeypatch):
    """What bench-map's copy stands for: the twin fitting its own gives the same model, bit for bit."""
    from mapdiffusion import end_stage, scene_gate

    for module, fit in ((end_stage, end_stage.fit_end_stage), (scene_gate, scene_gate.fit_scene_gate)):
        monkeypatch.setattr(module, fit.__name__, functools.partial(fit, steps=100))  # short fits
    patches = _patches_with_agents()
    sets = mm.fit_sets(patches, num_draws=2, seed=0, ends=True)
    method = mm.LearnedMethod("t+gate+ends", "unet1d", trust=True, scene_gate=True, end_stage=True)
    twin = dataclasses.replace(method, name="t+gate+ends:regression", regression=True)
    torch.manual_seed(0)
    donor = mm.build_model(method, 5, 16, 1, smoothing=3.0)
    mm.fit_gate(donor, sets, seed=3)
    online, joint = patches.gt + 0.3, patches.mask  # bench-map copies after the donor's spread stage
    mm.fit_spread(donor, method, patches, online, joint, steps=3, batch_size=2)
    torch.manual_seed(1)  # other starting weights everywhere
    refit = mm.build_model(twin, 5, 16, 1, smoothing=3.0)
    copied = copy.deepcopy(refit)
    mm.fit_gate(refit, sets, seed=3)
    map_bench._copy_fitted_gate(donor, copied)
    assert bool(copied.scene_gate.fitted) and bool(copied.end_stage.fitted)
    refitted, taken = refit.state_dict(), copied.state_dict()
    assert refitted.keys() == taken.keys()
    for name in refitted:
        assert torch.equal(taken[name], refitted[name]), name
    args = (patches, online, patches.mask, patches.classes, "deterministic", 1)
    np.testing.assert_array_equal(mm.refine_set(copied, twin, *args), mm.refine_set(refit, twin, *args))


def test_bench_map_keeps_each_trained_refiner_and_it_loads_back_to_the_same_refinement(tmp_path, monkeypatch):
    from mapdiffusion import end_stage, scene_gate
    from mapdiffusion.checkpoint import load_checkpoint, read_metadata

    for module, fit in ((end_stage, end_stage.fit_end_stage), (scene_gate, scene_gate.fit_scene_gate)):
        monkeypatch.setattr(module, fit.__name__, functools.partial(fit, steps=100))  # short fits
    patches = _patches_with_agents()
    method = mm.LearnedMethod("t+gate+ends", "unet1d", trust=True, scene_gate=True, end_stage=True)
    twin = dataclasses.replace(method, name="t+gate+ends:regression", regression=True)
    models = {m: mm.build_model(m, 5, 16, 1, smoothing=3.0) for m in (method, twin)}
    mm.fit_gate(models[method], mm.fit_sets(patches, num_draws=2, seed=0, ends=True))
    cfg = dataclasses.asdict(BenchConfig.quality())
    saved = kept_models.save_models(models, tmp_path / "models", {"bench_config": cfg, "t_trunc": 5})
    assert saved == {
        "t+gate+ends": "t+gate+ends.safetensors",
        twin.name: "t+gate+ends_regression.safetensors",
    }
    args = (patches, patches.gt + 0.3, patches.mask, patches.classes, "deterministic", 1)
    for m, model in models.items():
        path = tmp_path / "models" / saved[m.name]
        loaded = load_checkpoint(path)
        assert bool(loaded.scene_gate.fitted) == bool(model.scene_gate.fitted)
        np.testing.assert_array_equal(mm.refine_set(loaded, m, *args), mm.refine_set(model, m, *args))
        extra = read_metadata(path)["extra"]
        assert extra["method"] == dataclasses.asdict(m) and extra["t_trunc"] == 5
        assert extra["bench_config"]["train_steps"] == cfg["train_steps"]


def test_a_resumed_run_loads_only_a_refiner_of_its_own_settings_and_goes_on_with_its_random_state(
    tmp_path, caplog
):
    from mapdiffusion.checkpoint import read_metadata, save_checkpoint

    patches = _patches_with_agents()
    method = mm.LearnedMethod("t+trust", "unet1d", trust=True)
    model = mm.build_model(method, 5, 16, 1, smoothing=3.0).eval()
    keep = {"bench_config": dataclasses.asdict(BenchConfig.quality()), "t_trunc": 5, "training_digest": "abc"}
    torch.manual_seed(7)
    torch.rand(3)  # the run's state when the refiner is kept, not a fresh seed's
    kept_models.save_models({method: model}, tmp_path / "models", keep)
    after_keeping = torch.rand(4)
    torch.manual_seed(123)
    loaded = kept_models.resumed(tmp_path / "models", method, keep)
    torch.testing.assert_close(torch.rand(4), after_keeping, rtol=0, atol=0)
    assert not loaded.training
    args = (patches, patches.gt + 0.3, patches.mask, patches.classes, "deterministic", 1)
    np.testing.assert_array_equal(mm.refine_set(loaded, method, *args), mm.refine_set(model, method, *args))
    # another run's settings or data, or another method: trained again, the random state untouched
    twin = dataclasses.replace(method, name="t+trust:regression", regression=True)
    for other_keep, other_method in (
        ({**keep, "training_digest": "abd"}, method),
        ({**keep, "t_trunc": 6}, method),
        ({**keep, "bench_config": dataclasses.asdict(BenchConfig())}, method),
        (keep, twin),
    ):
        torch.manual_seed(5)
        fresh = torch.rand(2)
        torch.manual_seed(5)
        assert kept_models.resumed(tmp_path / "models", other_method, other_keep) is None
        torch.testing.assert_close(torch.rand(2), fresh, rtol=0, atol=0)
    assert "training_digest" in caplog.text and "not resuming" in caplog.text
    # a refiner kept without a random state (before it was kept) loads, and says so
    path = tmp_path / "models" / "t+trust.safetensors"
    extra = read_metadata(path)["extra"]
    del extra["torch_rng_state"]
    save_checkpoint(model, path, extra=extra)
    assert kept_models.resumed(tmp_path / "models", method, keep) is not None
    assert "keeps no random state" in caplog.text


def test_a_run_resumed_from_its_kept_refiners_scores_what_the_uninterrupted_run_scored(tmp_path, monkeypatch):
    from mapdiffusion.data import split_scenes

    from ..training.test_files_and_pairs import _data_writers

    writers = _data_writers()
    root = tmp_path / "data"
    for scene in ("0061", "0757"):  # a training place and a test place of BENCHMARK_SPLIT
        writers.write_scenarionet(root / "nuscenes_mini" / f"sd_nuscenes_v1.0-mini_scene-{scene}.pkl")
    monkeypatch.setattr(map_bench, "split_scenes", functools.partial(split_scenes, strict=False))
    methods = (mm.LearnedMethod("u", "unet1d"), mm.LearnedMethod("u+trust", "unet1d", trust=True))
    cfg = dataclasses.replace(
        BenchConfig.quick(),
        methods=methods,
        train_steps=4,
        ablation_steps=4,
        spread_steps=3,
        max_train_patches_per_scene=4,
        max_test_patches_per_scene=2,
        hidden_dim=16,
        num_samples=2,
        tune_patches=4,
    )
    out = tmp_path / "out"
    first = map_bench.run(root, out, cfg=cfg)
    assert first["resumed"] == [] and len(first["models"]) == 3
    twin = first["best_method"] + ":regression"
    (out / "models" / first["models"][twin]).unlink()  # the run stopped before its twin was kept
    resumed = map_bench.run(root, out, cfg=cfg, resume=True)
    assert resumed["resumed"] == [m.name for m in methods]  # and the twin trained again
    assert resumed["rows"] == first["rows"] and resumed["models"] == first["models"]
    again = map_bench.run(root, out, cfg=dataclasses.replace(cfg, train_steps=5), resume=True)
    assert again["resumed"] == []  # another budget: nothing kept is its own


def test_the_training_digest_follows_every_array_a_refiner_is_fitted_on():
    patches = _patches_with_agents()
    online, joint = patches.gt + 0.3, np.ones(patches.mask.shape, bool)  # joint: (B, N), as training_draws
    digest = kept_models.training_digest(patches, online, joint, patches)
    assert digest == kept_models.training_digest(patches, online.copy(), joint, patches)
    moved = dataclasses.replace(patches, agents=patches.agents + 1e-3)
    fewer = patches.subset(np.arange(len(patches) - 1))
    assert (
        len(
            {
                digest,
                kept_models.training_digest(moved, online, joint, patches),
                kept_models.training_digest(patches, online + 1e-3, joint, patches),
                kept_models.training_digest(patches, online, ~joint, patches),
                kept_models.training_digest(patches, online, joint, fewer),
            }
        )
        == 5
    )


def test_the_spread_calibrator_is_fitted_last_on_severity_1_maps_and_changes_the_spread_alone(monkeypatch):
    from mapdiffusion.spread_calibration import NUM_FEATURES

    patches = _patches_with_agents()
    method = mm.LearnedMethod("t+gate+ends", "unet1d", trust=True, scene_gate=True, end_stage=True)
    method = dataclasses.replace(method, spread_calibrator=True)
    model = mm.build_model(method, 5, 16, 1, smoothing=3.0)
    mm.fit_gate(model, mm.fit_sets(patches, num_draws=2, seed=0, ends=True))
    features, errors = mm.calibration_set(model, method, patches, seed=3, num_patches=5)
    assert features.shape == (len(errors), NUM_FEATURES) and len(errors) > 0 and (errors >= 0).all()
    online = patches.gt + 0.3
    args = (patches, online, patches.mask, patches.classes, "deterministic", 1)
    before, spread_before = mm.refine_set(model, method, *args, with_spread=True)
    mm.fit_calibrator(model, method, patches, seed=3)
    assert bool(model.spread_calibrator.fitted)
    after, spread_after = mm.refine_set(model, method, *args, with_spread=True)
    np.testing.assert_array_equal(after, before)
    assert not np.array_equal(spread_after, spread_before)
    # the views score the head's and the stage's spread, as before the calibrator
    for view in (map_bench._without_ends(method), map_bench._without_gate(method)):
        assert not view.spread_calibrator
    _, spread_view = mm.refine_set(model, map_bench._without_ends(method), *args, with_spread=True)
    _, spread_plain = mm.refine_set(
        model,
        dataclasses.replace(map_bench._without_ends(method), spread_calibrator=True),
        *args,
        with_spread=True,
    )
    assert not np.array_equal(spread_view, spread_plain)
    # fitted in the spread stage, after the head's spread, for the methods with a spread row only
    fitted = []
    monkeypatch.setattr(
        mm, "fit_calibrator", lambda model, method, patches, *a, **k: fitted.append((method.name, patches))
    )
    cfg = dataclasses.replace(BenchConfig.quick(), spread_steps=0)
    map_bench._spread_stage(None, method, "train", None, None, cfg, None)
    map_bench._spread_stage(None, method, "train", None, None, cfg, None, "train + WOMD")
    twin = dataclasses.replace(method, name="t:regression", regression=True)
    map_bench._spread_stage(None, twin, "train", None, None, cfg, None)
    assert fitted == [("t+gate+ends", "train"), ("t+gate+ends", "train + WOMD")]
    assert [m.spread_calibrator for m in BenchConfig.quality().methods] == [True]


def test_the_calibration_set_holds_every_component_together_and_each_alone():
    patches = _patches_with_agents()  # 3 patches: every draw of patches takes them all
    method = dataclasses.replace(mm.LearnedMethod("t+trust", "unet1d", trust=True), spread_calibrator=True)
    model = mm.build_model(method, 5, 16, 1, smoothing=3.0)  # fresh: returns the online map

    def points(components, seed):
        return mm.calibration_set(model, method, patches, seed=seed, components=components)

    both = points(("all", "rotation"), 3)
    together, rotation = points(("all",), 3), points(("rotation",), 4)  # component i: seed + i
    for got, a, b in zip(both, together, rotation):  # features, then errors
        torch.testing.assert_close(got, torch.cat([a, b]), rtol=0, atol=0)
    assert rotation[1].mean() < together[1].mean()  # a rotation alone is the smaller error
    assert mm.CALIBRATION_COMPONENTS[0] == "all" and len(mm.CALIBRATION_COMPONENTS) == 6
    assert len(mm.calibration_set(model, method, patches, seed=3)[1]) > len(both[1])  # the default: all six
    with pytest.raises(ValueError, match="components"):
        points((), 3)
    with pytest.raises(ValueError, match="wobble"):
        points(("all", "wobble"), 3)


def test_a_map_is_labelled_mended_where_moving_its_ends_lowers_its_error():
    from mapdiffusion.end_stage import ideal_end_moves

    patches = _patches_with_agents()
    sets = mm.fit_sets(patches, num_draws=4, seed=0, ends=True)
    assert len(sets.maps) == len(sets.truncated)

    class Oracle:  # the ground truth's moves, on the slots the ground truth has
        def moves(self, x, m, classes):
            moves = torch.zeros(*x.shape[:2], 2)
            gt = next(g for y, _, _, g, _ in sets.maps if y is x)
            moves[:, : gt.shape[1]] = ideal_end_moves(x[:, : gt.shape[1]], gt)
            return moves * m[..., None]

    class Still:
        def moves(self, x, m, classes):
            return torch.zeros(*x.shape[:2], 2)

    assert not mm.stage_gain_labels(Still(), sets).any()  # moving nothing mends nothing
    mended = mm.stage_gain_labels(Oracle(), sets)
    assert mended[sets.truncated].float().mean() > 0.9  # a cut map is mended by its true ends
    assert not mm.stage_gain_labels(Oracle(), sets, margin=1e3).any()
    with pytest.raises(ValueError, match="ends=True"):
        mm.stage_gain_labels(Still(), mm.fit_sets(patches, num_draws=1, seed=0))


def test_the_quality_run_fits_its_post_training_stages_on_the_womd_training_scenes_too(tmp_path):
    from mapdiffusion.bench.map_data import build_patch_set
    from mapdiffusion.data import discover_scenes, womd_split

    from ..training.test_files_and_pairs import _data_writers

    writers = _data_writers()
    root = tmp_path / "data"
    writers.write_womd(root / "womd" / "tfrecord-00000-of-00001_feedc0ffee123456.json.gz")  # a train scene
    writers.write_womd(root / "womd" / "tfrecord-00002-of-00001_feedc0ffee123456.json.gz")  # a test scene
    refs = discover_scenes(root)
    assert [womd_split(r.name).value for r in refs] == ["train", "test"]
    train = build_patch_set(refs[1:], tmp_path / "cache", max_patches_per_scene=3, seed=0)  # stands in
    quality = BenchConfig.quality()
    assert quality.womd_fit_patches_per_scene > 0 == BenchConfig().womd_fit_patches_per_scene
    cfg = dataclasses.replace(quality, womd_fit_patches_per_scene=2)
    gate = map_bench._fit_patches(refs, train, tmp_path / "cache", cfg)
    womd = build_patch_set(refs[:1], tmp_path / "cache", max_patches_per_scene=2, seed=cfg.seed)
    assert len(womd) == 2 and len(gate) == len(train) + 2
    n = train.gt.shape[1]
    np.testing.assert_array_equal(gate.gt[: len(train), :n], train.gt)
    np.testing.assert_array_equal(
        gate.gt[len(train) :, : womd.gt.shape[1]], womd.gt
    )  # the test scene stays out
    # without the setting, with WOMD in training already, with no gate, or with no WOMD scene: train alone
    for other, scenes in (
        (BenchConfig(), refs),
        (dataclasses.replace(cfg, womd_train=True), refs),
        (dataclasses.replace(cfg, methods=METHODS), refs),
        (cfg, []),
    ):
        assert map_bench._fit_patches(scenes, train, tmp_path / "cache", other) is train
