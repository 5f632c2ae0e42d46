"""The prediction benchmark: its configurations, joint training, report and an end-to-end run."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
import torch

from mapdiffusion.bench import predict_bench as pb
from mapdiffusion.bench import predict_methods as pm
from mapdiffusion.bench.predict_data import PredictionSet, map_vectors, qcnet_inputs, vectornet_inputs
from mapdiffusion.data.prediction import PredictionSamples

ROW_KEYS = {
    "predictor",
    "map",
    "stage",
    "core",
    "seed",
    "minADE",
    "minFDE",
    "MR",
    "minAHE",
    "minFHE",
    "split",
    "horizon",
    "subset",
}


def _toy_set(num=6, n=3, p=5, hist=4, fut=6, seed=0) -> PredictionSet:
    """Straight lanes along x with an agent driving along y = 0; online maps shifted by 0.5 m."""
    rng = np.random.default_rng(seed)
    xs = np.linspace(-10, 20, p)
    gt = np.stack([np.stack([xs, np.full(p, y)], -1) for y in (-2.0, 0.0, 2.0)][:n]).astype(np.float32)
    gt = np.broadcast_to(gt, (num, n, p, 2)).copy()
    speed = rng.uniform(3, 8, size=(num, 1))
    t_h = np.arange(-hist, 1) * 0.1
    t_f = np.arange(1, fut + 1) * 0.1
    samples = PredictionSamples(
        gt=gt,
        gt_mask=np.ones((num, n), bool),
        classes=np.tile(np.array([0, 3, 1])[:n], (num, 1)),
        history=np.stack([speed * t_h, 0 * t_h + np.zeros((num, 1))], -1).astype(np.float32),
        history_heading=np.zeros((num, hist + 1), np.float32),
        history_mask=np.ones((num, hist + 1), bool),
        future=np.stack([speed * t_f, 0 * t_f + np.zeros((num, 1))], -1).astype(np.float32),
        future_heading=np.zeros((num, fut), np.float32),
        future_mask=np.ones((num, fut), bool),
        scenes=np.array(["toy"] * num),
    )
    online_mask = np.ones((num, n), bool)
    online_mask[0, -1] = False  # a dropped element
    return PredictionSet(samples, gt + np.float32(0.5), online_mask)


def test_default_variants_cover_every_stage_and_core_once():
    names = [v.name for v in pm.default_variants()]
    assert len(names) == len(set(names)) == 16
    assert {"qcnet:none", "vectornet:none", "qcnet:online+refiner:pt2pl:unet1d"} <= set(names)
    assert "qcnet:online+diffusion:pl2pl:transformer" in names
    assert "qcnet:online+diffusion:pl2pl:unet1d" not in names  # no ordered axis in pl2pl sets
    for stage in pm.QCNET_STAGES:
        assert any(n.startswith(f"qcnet:online+diffusion:{stage}:") for n in names)
    assert {"vectornet:online+diffusion:unet1d", "vectornet:online+diffusion:transformer"} <= set(names)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(predictor="hivt", map="gt"), "predictor"),
        (dict(predictor="qcnet", map="hd"), "map"),
        (dict(predictor="qcnet", map="online+diffusion", stage="pt2pl", core="mlp"), "core"),
        (dict(predictor="qcnet", map="online+diffusion", stage="a2m", core="unet1d"), "stage"),
        (dict(predictor="qcnet", map="online+diffusion", stage="pl2pl", core="unet1d"), "unordered"),
    ],
)
def test_bad_variants_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        pm.Variant(**kw)


def test_host_inputs_keep_the_online_elements_and_pair_them_with_their_ground_truth():
    pset = _toy_set()
    inputs, gt_rows = vectornet_inputs(pset, np.array([0, 1]), "online")
    # sample 0 lost one element: 2 + 3 polylines of 4 vectors each
    assert inputs["map_polyline_batch"].tolist() == [0, 0, 1, 1, 1]
    assert inputs["map_vectors"].shape == (20, 9) and gt_rows.shape == (20, 9)
    torch.testing.assert_close(inputs["map_vectors"][:, :4] - gt_rows[:, :4], torch.full((20, 4), 0.5))
    torch.testing.assert_close(inputs["map_vectors"][:, 4:], gt_rows[:, 4:])  # classes and ids
    gt_inputs, _ = vectornet_inputs(pset, np.array([0]), "gt")
    assert gt_inputs["map_polyline_batch"].tolist() == [0, 0, 0]
    q = qcnet_inputs(pset, np.array([0, 1]), "online")
    pt = q["map_data"]["map_point"]
    torch.testing.assert_close(pt["position"] - pt["gt_position"], torch.full_like(pt["position"], 0.5))
    assert q["map_data"]["map_polygon"].num_nodes == 5
    rows, index, batch = map_vectors(
        torch.zeros(1, 2, 3, 2), torch.tensor([[True, False]]), torch.zeros(1, 2)
    )
    assert rows.shape == (2, 9) and index.tolist() == [0, 0] and batch.tolist() == [0]


@pytest.mark.parametrize(
    "variant",
    [
        pm.Variant("qcnet", "online+diffusion", "pt2pl", "unet1d"),
        pm.Variant("qcnet", "online+diffusion", "pl2pl", "transformer"),
        pm.Variant("qcnet", "online+diffusion", "cart", "transformer"),
        pm.Variant("vectornet", "online+diffusion", "-", "unet1d"),
    ],
)
@pytest.mark.parametrize("decoder", ["regress", "targets"])
def test_the_host_loss_trains_the_refiner_it_is_not_detached(variant, decoder):
    from mapdiffusion.models.vectornet_predictor import trajectory_loss

    pset = _toy_set()
    settings = pm.TrainSettings(steps=1, batch_size=4, hidden_dim=16, refiner_hidden_dim=16, decoder=decoder)
    model = pm.build(variant, pset, settings, seed=0)
    for p in model.refiner.parameters():  # give the zero-initialised output layers values
        p.data.add_(0.01 * torch.randn_like(p))
    idx = np.arange(4)
    inputs, _ = model.inputs(pset, idx)
    host = trajectory_loss(
        model.predict(inputs),
        torch.as_tensor(pset.samples.future[idx]),
        torch.as_tensor(pset.samples.future_mask[idx]),
    )
    host.total.backward()  # the host loss alone, no diffusion loss
    own = {id(p) for p in model.host.parameters()}
    grads = [p.grad for p in model.refiner.parameters() if id(p) not in own]
    assert grads and any(g is not None and g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("decoder", ["regress", "targets"])
def test_a_fresh_refiner_leaves_the_host_prediction_unchanged(decoder):
    pset = _toy_set()
    settings = pm.TrainSettings(hidden_dim=16, refiner_hidden_dim=16, decoder=decoder)
    plain = pm.build(pm.Variant("qcnet", "online"), pset, settings, seed=3).eval()
    wrapped = pm.build(
        pm.Variant("qcnet", "online+diffusion", "all", "transformer"), pset, settings, seed=3
    ).eval()
    np.testing.assert_array_equal(pm.predict(plain, pset), pm.predict(wrapped, pset))


def test_reliance_config_holds_the_unrefined_maps_and_each_predictor_has_its_settings():
    cfg = pb.PredictBenchConfig.reliance(seeds=(0,))
    assert {(v.predictor, v.map) for v in cfg.variants} == {
        (p, m) for p in pm.PREDICTORS for m in ("none", "gt", "online")
    }
    assert cfg.settings(pm.Variant("vectornet", "gt")) is cfg.train_vectornet
    assert cfg.settings(pm.Variant("qcnet", "gt")) is cfg.train
    with pytest.raises(ValueError, match="eval_split"):
        pb.PredictBenchConfig(eval_split="train")


def test_mirrored_negates_every_y_and_heading_and_twice_is_the_identity():
    from mapdiffusion.bench.predict_data import mirrored

    pset = _toy_set()
    pset.samples.history_heading[:] = 0.2
    m = mirrored(pset)
    np.testing.assert_array_equal(m.samples.gt[..., 1], -pset.samples.gt[..., 1])
    np.testing.assert_array_equal(m.online[..., 0], pset.online[..., 0])
    np.testing.assert_array_equal(m.samples.history_heading, -pset.samples.history_heading)
    np.testing.assert_array_equal(m.online_mask, pset.online_mask)
    twice = mirrored(m)
    for key in ("gt", "history", "future", "future_heading", "history_heading"):
        np.testing.assert_array_equal(getattr(twice.samples, key), getattr(pset.samples, key))


def test_ema_evaluates_the_moving_average_of_the_weights():
    pset = _toy_set()
    settings = pm.TrainSettings(steps=4, batch_size=4, hidden_dim=16, ema=0.5)
    model = pm.build(pm.Variant("vectornet", "gt"), pset, settings, seed=0)
    average = [p.detach().clone() for p in model.parameters()]

    def record(opt, *_):  # the weights after every step, averaged by hand
        for a, p in zip(average, model.parameters()):
            a.mul_(0.5).add_(0.5 * p.detach())

    from torch.optim.optimizer import register_optimizer_step_post_hook

    handle = register_optimizer_step_post_hook(record)
    try:
        pm.train(model, pset, settings, seed=0)
    finally:
        handle.remove()
    for a, p in zip(average, model.parameters()):
        torch.testing.assert_close(p.detach(), a)
    with pytest.raises(ValueError, match="ema"):
        pm.TrainSettings(ema=1.0)


def test_refiner_sizes_pick_the_bench_sizes_or_the_adapter_defaults():
    from mapdiffusion.adapters.qcnet_stages import DEFAULT_DENOISERS

    pset = _toy_set()
    variant = pm.Variant("qcnet", "online+diffusion", "all", "unet1d")
    bench = pm.TrainSettings(hidden_dim=16, refiner_hidden_dim=24, refiner_depth=2, refiner_heads=2)
    refiner = pm.build(variant, pset, bench, seed=0).refiner
    for stage in ("pt2pl", "cart", "pl2pl"):
        d = refiner.diffusion[stage].config.denoiser
        assert (d.hidden_dim, d.depth, d.num_heads) == (24, 2, 2)
    assert refiner.diffusion["pl2pl"].config.denoiser.set_inducing == 0  # the bench's full set attention
    library = pm.build(
        variant, pset, pm.TrainSettings(hidden_dim=16, refiner_sizes="library"), seed=0
    ).refiner
    for stage, expected in DEFAULT_DENOISERS.items():
        d = library.diffusion[stage].config.denoiser
        assert {k: getattr(d, k) for k in expected} == expected
    with pytest.raises(ValueError, match="refiner_sizes"):
        pm.TrainSettings(refiner_sizes="tiny")


def test_no_map_feeds_the_host_an_empty_map():
    pset = _toy_set()
    inputs, gt_rows = vectornet_inputs(pset, np.array([0, 1]), "none")
    assert inputs["map_vectors"].shape == (0, 9) and gt_rows.shape == (0, 9)
    assert inputs["map_polyline_batch"].numel() == 0
    q = qcnet_inputs(pset, np.array([0, 1]), "none")
    assert q["map_data"]["map_polygon"].num_nodes == 0 and q["map_data"].num_graphs == 2
    model = pm.build(pm.Variant("qcnet", "none"), pset, pm.TrainSettings(hidden_dim=16), seed=0).eval()
    assert np.isfinite(pm.predict(model, pset)).all()
    with pytest.raises(ValueError, match="source"):
        pset.points("hd")


def test_the_capacity_control_trains_without_its_diffusion_loss():
    control = pm.Variant("qcnet", "online+refiner", "pt2pl", "unet1d")
    assert control.source == "online" and control.diffusion_weight_scale == 0.0
    assert pm.Variant("qcnet", "online+diffusion", "pt2pl", "unet1d").diffusion_weight_scale == 1.0
    pset = _toy_set()

    def trained(variant, weight):
        settings = pm.TrainSettings(
            steps=3, batch_size=4, hidden_dim=16, refiner_hidden_dim=16, diffusion_weight=weight
        )
        model = pm.build(variant, pset, settings, seed=0)
        info = pm.train(model, pset, settings, seed=0)
        return [p.detach().clone() for p in model.parameters()], info

    # the control ends where it ends whatever the diffusion weight: that loss never reaches it
    light, info = trained(control, 1.0)
    heavy, _ = trained(control, 1e4)
    assert info["diffusion_loss"] > 0  # measured, but not minimised
    for a, b in zip(light, heavy, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    refined = pm.Variant("qcnet", "online+diffusion", "pt2pl", "unet1d")
    light, _ = trained(refined, 1.0)
    heavy, _ = trained(refined, 1e4)
    assert any(not torch.equal(a, b) for a, b in zip(light, heavy, strict=True))


def test_subset_metrics_come_from_one_prediction_pass():
    pset = _toy_set()
    model = pm.build(pm.Variant("vectornet", "gt"), pset, pm.TrainSettings(hidden_dim=16), seed=0).eval()
    keep = np.array([True, False, True, False, True, False])
    out = pm.evaluate(model, pset, {"all": np.ones(6, bool), "half": keep})
    assert out["all"] == pm.evaluate(model, pset)
    assert out["half"]["count"] == 3
    with pytest.raises(ValueError, match="half"):
        pm.evaluate(model, pset, {"half": keep[:3]})


def test_map_reliance_needs_two_sigma_on_minfde_and_mr():
    def row(map_, minfde, mr, seed):
        base = dict(predictor="qcnet", map=map_, stage="-", core="-", seed=seed, split="test")
        return {**base, "minADE": 1.0, "minFDE": minfde, "MR": mr, "minAHE": 10.0, "minFHE": 5.0}

    gt = [row("gt", 2.0, 0.30, 0), row("gt", 2.1, 0.32, 1)]
    none = [row("none", 3.0, 0.50, 0), row("none", 3.1, 0.52, 1)]
    online = [row("online", 2.5, 0.40, 0), row("online", 2.6, 0.42, 1)]
    rel = pb.map_reliance(gt + none + online, "test")["qcnet"]
    assert rel["ok"] and rel["minFDE vs none"]["margin"] == pytest.approx(1.0)
    assert rel["minFDE vs online"]["sigmas"] == pytest.approx(0.5 / np.hypot(0.05, 0.05))
    close = [row("online", 2.02, 0.40, 0), row("online", 2.12, 0.42, 1)]  # inside the spread
    assert not pb.map_reliance(gt + none + close, "test")["qcnet"]["ok"]
    assert not pb.map_reliance(gt + online, "test")["qcnet"]["ok"]  # no `none` row
    assert "NOT shown" in pb.format_table(gt + none + close, "test")
    one_seed = pb.map_reliance(gt[:1] + none[:1] + online[:1], "test")["qcnet"]
    assert not one_seed["ok"] and np.isnan(one_seed["minFDE vs none"]["sigmas"])


def test_summary_reports_change_and_gap_recovered():
    def row(map_, minfde, seed, stage="-", core="-"):
        base = dict(predictor="qcnet", map=map_, stage=stage, core=core, seed=seed, split="test")
        return {**base, "minADE": 1.0, "minFDE": minfde, "MR": 0.5, "minAHE": 10.0, "minFHE": 5.0}

    rows = [row("gt", 2.0, 0), row("gt", 2.0, 1), row("online", 3.0, 0), row("online", 3.0, 1)]
    rows += [
        row("online+diffusion", 2.4, 0, "pt2pl", "unet1d"),
        row("online+diffusion", 2.6, 1, "pt2pl", "unet1d"),
    ]
    entries = {e["key"][1]: e for e in pb.summarize(rows, "test")}
    diff = entries["online+diffusion"]
    assert diff["minFDE"] == pytest.approx((2.5, 0.1))
    assert diff["change"]["minFDE"] == pytest.approx(100 * (2.5 - 3.0) / 3.0)
    assert diff["gap"]["minFDE"] == pytest.approx(0.5)
    assert "minADE" not in diff["gap"]  # no gap to recover
    table = pb.format_table(rows, "test")
    assert "gap recovered" in table and "-16.7%" in table


def _small_root(shared_data, root, per_split=2):
    """A data root with the benchmark's places and ``per_split`` WOMD scenes of each split, by symlinks."""
    root.mkdir(parents=True)
    for name in ("av2", "nuscenes_mini"):
        (root / name).symlink_to(shared_data / name)
    womd = sorted((shared_data / "womd").glob("*.json.gz")) if (shared_data / "womd").is_dir() else []
    if womd:
        from mapdiffusion.data.splits import womd_split

        (root / "womd").mkdir()
        chosen = {}
        for path in womd:
            chosen.setdefault(womd_split("womd:" + path.name.removesuffix(".json.gz")), []).append(path)
        for paths in chosen.values():
            for path in paths[:per_split]:
                (root / "womd" / path.name).symlink_to(path)
    return root


def test_end_to_end_on_real_data(shared_data, tmp_path):
    variants = (
        pm.Variant("qcnet", "none"),
        pm.Variant("qcnet", "online+diffusion", "cart", "transformer"),
        pm.Variant("vectornet", "online+diffusion", "-", "unet1d"),
    )
    cfg = pb.PredictBenchConfig(
        seeds=(0,),
        train=pm.TrainSettings(steps=3, hidden_dim=16, decoder="targets"),
        train_vectornet=pm.TrainSettings(steps=3, hidden_dim=16, decoder="targets"),
        horizons=(3.0, 6.0),
        max_train_per_scene=4,
        max_test_per_scene=4,
        variants=variants,
    )
    data = _small_root(shared_data, tmp_path / "data")
    extra = tmp_path / "extra"  # another root of the same layout: two of the nuScenes scenes
    (extra / "nuscenes_mini").mkdir(parents=True)
    for name in ("sd_nuscenes_v1.0-mini_scene-0061.pkl", "sd_nuscenes_v1.0-mini_scene-0757.pkl"):
        (extra / "nuscenes_mini" / name).symlink_to(shared_data / "nuscenes_mini" / name)
    result = pb.run(data, tmp_path / "out", test_data=extra, cfg=cfg)
    tmp_path = tmp_path / "out"
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(result["rows"]))
    assert {r["split"] for r in saved["rows"]} == {"test", "extra"}
    assert {r["horizon"] for r in saved["rows"]} == {3.0, 6.0}
    assert {r["subset"] for r in saved["rows"]} == {"all", "turning"}
    assert len(saved["rows"]) == 2 * 2 * 2 * len(variants)  # horizons, splits, subsets
    for r in saved["rows"]:
        assert set(r) == ROW_KEYS
        if r["subset"] == "all":
            assert all(np.isfinite(r[m]) for m in ("minADE", "minFDE", "MR", "minAHE", "minFHE"))
    assert (tmp_path / "prediction.png").stat().st_size > 10_000
    assert result["num_samples"]["3.0"]["test"]["all"] <= 4 * (4 + 2)  # 4 places + 2 WOMD scenes
    with pytest.raises(ValueError, match="no scenes"):
        pb.run(data, tmp_path, test_data=tmp_path / "empty", cfg=cfg)


def test_samples_and_online_maps_are_cached_and_reread_exactly(tmp_path, monkeypatch):
    from mapdiffusion.bench import predict_data as pd
    from mapdiffusion.data.discover import SceneRef, SourceKind
    from mapdiffusion.data.prediction import PredictionConfig

    toy = _toy_set().samples
    scene_file = tmp_path / "scene.pkl"
    scene_file.write_bytes(b"x")
    refs = [SceneRef("nuscenes:toy", SourceKind.NUSCENES, scene_file, (scene_file,))]
    monkeypatch.setattr(pd, "prediction_samples", lambda *a, **k: toy)
    first = pd.build_prediction_set(refs, PredictionConfig(), tmp_path / "cache", seed=3)

    def fail(*a, **k):
        raise AssertionError("rebuilt although cached")

    monkeypatch.setattr(pd, "prediction_samples", fail)
    monkeypatch.setattr(pd, "simulate_online_map", fail)
    again = pd.build_prediction_set(refs, PredictionConfig(), tmp_path / "cache", seed=3)
    np.testing.assert_array_equal(again.online, first.online)
    np.testing.assert_array_equal(again.online_mask, first.online_mask)
    np.testing.assert_array_equal(again.samples.gt, toy.gt)
    assert (first.online != toy.gt).any()  # a simulated map, not the ground truth
    with pytest.raises(AssertionError, match="rebuilt"):  # another seed is another online map
        pd.build_prediction_set(refs, PredictionConfig(), tmp_path / "cache", seed=4)
    # the same bytes elsewhere (a copy, a re-mount) are read from the cache; other bytes are not
    (tmp_path / "moved").mkdir()
    moved = tmp_path / "moved" / "scene.pkl"
    moved.write_bytes(b"x")
    refs = [SceneRef("nuscenes:toy", SourceKind.NUSCENES, moved, (moved,))]
    np.testing.assert_array_equal(
        pd.build_prediction_set(refs, PredictionConfig(), tmp_path / "cache", seed=3).online, first.online
    )
    moved.write_bytes(b"y")
    stat = moved.stat()  # a new time too: a process keeps a digest while size and times stay
    os.utime(moved, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    with pytest.raises(AssertionError, match="rebuilt"):
        pd.build_prediction_set(refs, PredictionConfig(), tmp_path / "cache", seed=3)


def test_a_variant_name_parses_back_to_the_variant():
    variants = [*pm.default_variants(), pm.Variant("vectornet", "online+refiner", "-", "transformer")]
    for v in variants:
        assert pm.Variant.parse(v.name) == v


@pytest.mark.parametrize(
    "name, match",
    [
        ("hivt:gt", "predictor one of"),
        ("qcnet", "PREDICTOR:MAP"),
        ("qcnet:gt:pt2pl", "takes no stage"),
        ("qcnet:online+diffusion:unet1d", "qcnet:MAP:STAGE:CORE"),
        ("vectornet:online+diffusion:-:unet1d", "vectornet:MAP:CORE"),
        ("qcnet:online+diffusion:pl2pl:unet1d", "only the transformer"),
        ("qcnet:bogus", "map must be one of"),
    ],
)
def test_bad_variant_names_raise(name, match):
    with pytest.raises(ValueError, match=match):
        pm.Variant.parse(name)


def _run_folder(root, name, seeds, variants, horizon=3.0, **config):
    rows = [
        {
            "predictor": v.predictor,
            "map": v.map,
            "stage": v.stage,
            "core": v.core,
            "seed": s,
            "minADE": 1.0 + s,
            "minFDE": 2.0 + s + (v.map == "online"),
            "MR": 0.2,
            "minAHE": 10.0,
            "minFHE": 5.0,
            "split": "test",
            "horizon": horizon,
            "subset": subset,
        }
        for v in variants
        for s in seeds
        for subset in ("all", "turning")
    ]
    cfg = {**json.loads(json.dumps(dataclasses.asdict(pb.PredictBenchConfig()), default=float)), **config}
    cfg |= {"seeds": list(seeds), "horizons": [horizon], "variants": [v.name for v in variants]}
    result = {
        "config": cfg,
        "num_samples": {str(horizon): {"train": 5}},
        "online_error_m": {str(horizon): {"test": 1.0}},
        "seconds": 10.0,
        "timing": [{"name": v.name, "seed": s} for v in variants for s in seeds],
        "rows": rows,
    }
    folder = root / name
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps(result))
    return folder


def test_merge_joins_per_seed_runs_and_refuses_what_does_not_belong_together(tmp_path, capsys):
    base = [pm.Variant("vectornet", "gt"), pm.Variant("vectornet", "online")]
    ref = pm.Variant("vectornet", "online+diffusion", "-", "transformer")
    a = _run_folder(tmp_path, "a", (0, 1), base)
    b = _run_folder(tmp_path, "b", (0,), [ref])
    c = _run_folder(tmp_path, "c", (1,), [ref])
    merged = pb.merge_results([a, b, c], tmp_path / "out")
    assert len(merged["rows"]) == 2 * 2 * 2 + 2 + 2
    assert merged["config"]["seeds"] == [0, 1] and merged["seconds"] == 30.0
    assert merged["config"]["variants"] == [v.name for v in (*base, ref)]
    assert json.loads((tmp_path / "out" / "results.json").read_text())["rows"] == merged["rows"]
    entries = {e["key"][1]: e for e in pb.summarize(merged["rows"], "test", 3.0)}
    assert entries["online+diffusion"]["seeds"] == 2
    with pytest.raises(ValueError, match="repeats the row"):
        pb.merge_results([a, b, b], tmp_path / "out2")
    other = _run_folder(tmp_path, "d", (2,), [ref], stride=10)
    with pytest.raises(ValueError, match="other stride"):
        pb.merge_results([a, other], tmp_path / "out3")
    with pytest.raises(ValueError, match="has no results.json"):
        pb.merge_results([a, tmp_path / "missing"], tmp_path / "out4")
    with pytest.raises(ValueError, match="at least one"):
        pb.merge_results([], tmp_path / "out5")
    from mapdiffusion.cli import main as cli_main

    cli_main(["bench-predict", "--merge", str(a), str(b), str(c), "--out", str(tmp_path / "cli")])
    printed = capsys.readouterr().out
    assert "online+diffusion" in printed and "merged 3 runs" in printed


def test_cli_picks_variants_seeds_horizons_and_a_shared_cache(tmp_path, monkeypatch):
    seen = {}

    def fake_run(data, out, test_data, cfg, cache):
        seen.update(cfg=cfg, cache=cache)
        return {
            "num_samples": {},
            "online_error_m": {},
            "seconds": 0.0,
            "rows": [],
            "config": {"horizons": []},
        }

    monkeypatch.setattr(pb, "run", fake_run)
    from mapdiffusion.cli import main as cli_main

    argv = [
        "bench-predict",
        "--data",
        str(tmp_path),
        "--out",
        str(tmp_path / "o"),
        "--cache",
        str(tmp_path / "c"),
    ]
    cli_main(
        [*argv, "--variants", "vectornet:online+refiner:transformer", "--seeds", "1", "2", "--horizons", "6"]
    )
    cfg = seen["cfg"]
    assert cfg.variants == (pm.Variant("vectornet", "online+refiner", "-", "transformer"),)
    assert cfg.seeds == (1, 2) and cfg.horizons == (6.0,) and seen["cache"] == tmp_path / "c"
    with pytest.raises(SystemExit, match="--variants: variant 'qcnet:gt:x'"):
        cli_main([*argv, "--variants", "qcnet:gt:x"])
    with pytest.raises(SystemExit, match="horizons must be positive"):
        cli_main([*argv, "--horizons", "-3"])
    with pytest.raises(SystemExit, match="--data is required"):
        cli_main(["bench-predict", "--out", str(tmp_path)])
