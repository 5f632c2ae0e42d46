"""``mapdiffusion bench-map``: train map refiners on real patches of some places, test on others.

Protocol (every number a model is judged on comes from places it never trained on):

1. Ground-truth patches (60 m × 30 m, P = 20) along moving vehicles of the training scenes
   (``BENCHMARK_SPLIT``: av2 7fab2350 and nuScenes 0061/0103/0553/0655) and of the test scenes (av2
   adcf7d18, the av2 forecasting scenario, nuScenes 0757/0796), with the agent tracks seen in each
   patch over the past 2 s.
2. Training online maps from the error simulator under a mixture of conditions (clean, single
   components, all components; severity up to 2); test online maps under each evaluated condition
   with fixed seeds.
3. ``t_trunc`` is the first step whose diffusion noise reaches the RMS per-coordinate error (latent
   units) of the training online maps at severity 1: the truncated start then carries as much noise as
   the map has error.
4. Baselines are tuned on training online maps; learned refiners are trained on them. The test split
   is only ever scored.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from mapdiffusion.bench import map_methods as mm
from mapdiffusion.bench.kept_models import file_name, resumed, save_models, training_digest
from mapdiffusion.bench.map_data import (
    PatchSet,
    build_patch_set,
    concatenate_patch_sets,
    simulate,
    training_draws,
)
from mapdiffusion.bench.map_report import coverage, format_table, score, spearman
from mapdiffusion.data import SourceKind, discover_scenes, split_scenes
from mapdiffusion.evaluation.baselines import Baseline, apply_baseline, tune_baseline
from mapdiffusion.schedules import NoiseSchedule

log = logging.getLogger(__name__)

AP_CONDITIONS = ((1.0, "all"), (1.0, "dropout"), (1.0, "false_positive"))
"""Chamfer AP (slow: 100-point resampling of every pair) is scored where elements go missing or
appear, at each method's default setting (deterministic start, one step); ``ap`` is null elsewhere."""
COMPONENTS = ("offset", "rotation", "bending", "jitter", "truncation", "dropout", "false_positive")
SEVERITIES = (0.0, 0.5, 1.0, 2.0)
METHODS = (
    mm.LearnedMethod("unet1d", "unet1d"),
    mm.LearnedMethod("transformer", "transformer"),
    mm.LearnedMethod("transformer+agents", "transformer", agents=True),
    mm.LearnedMethod("unet1d+trust", "unet1d", trust=True),
)


QUALITY_METHODS = (
    mm.LearnedMethod(
        "transformer+neighbours+trust+gate+ends",
        "transformer",
        neighbours=8,
        trust=True,
        scene_gate=True,
        end_stage=True,
        spread_calibrator=True,
    ),
)
"""The refiner of the quality run: the Transformer reading its 8 nearest points on other elements,
with a trust head that picks per element the online element, its refinement or either smoothed, a
scene gate that keeps the online side of that choice on maps it judges untruncated, and an end stage
that, where the gate opens, returns each element's online side with its ends moved, and a spread
calibrator (fitted last, on severity-1 maps of the training patches) that gives every returned
point its spread. The run also scores the same model with its end stage off (the name without
``+ends``) and with both off (the name without ``+gate+ends``), each with its head's and stage's
spread."""


@dataclass(frozen=True)
class BenchConfig:
    """Budget of a run on 2 cores: ``quick()`` under 2 minutes, the default about 13 (limit: 3 and 15).

    ``quality()`` is no part of that budget: one refiner with the neighbour layer, trained 6× longer
    on 8 error draws per patch (chosen on place-held-out validation,
    ``benchmarks/map_place_validation.py``), with a trust head, a scene gate and an end stage (scored
    with the stage off, and the gate, too), the gate, the stage and the calibrator fitted on 8
    patches of each WOMD training scene too, and its regression twin; over its 30-minute target
    (6570 s when last timed, session 32, on a day that trained 2.0x slower than session 24: its two
    trainings 3518 s of it, the stages after training 657 s; the WOMD patches' first build, 321 s,
    was cached).
    """

    train_steps: int = 600
    ablation_steps: int = 600
    num_draws: int = 3
    max_test_patches_per_scene: int = 25
    max_train_patches_per_scene: int | None = None
    hidden_dim: int = 64
    depth: int = 1
    batch_size: int = 16
    lr: float = 1e-3
    num_samples: int = 8
    tune_patches: int = 48
    # share of training scenes given the deterministic-start state (MapDiffusion.loss); chosen on
    # validation L2 (training patches, fresh errors), never on the test split
    deterministic_fraction: float = 0.5
    # the spread stage (mm.fit_spread) of the methods with a trust head, after their training
    spread_steps: int = 600
    seed: int = 0
    methods: tuple[mm.LearnedMethod, ...] = METHODS
    # train on the WOMD training scenes too (their patches capped at max_womd_patches_per_scene);
    # the test split stays the named places either way, so runs with and without compare
    womd_train: bool = False
    max_womd_patches_per_scene: int = 20
    # fit the stages fitted after training on this many patches of each WOMD training scene too,
    # beside the training patches (0: on those alone): the scene gate and the end stage, which read
    # the online map alone, and the spread calibrator, which learns the returned map's error
    womd_fit_patches_per_scene: int = 0

    @classmethod
    def quick(cls) -> BenchConfig:
        return cls(
            train_steps=100,
            ablation_steps=100,
            spread_steps=30,
            num_draws=1,
            max_test_patches_per_scene=6,
            max_train_patches_per_scene=40,
            hidden_dim=32,
            depth=1,
            num_samples=4,
            tune_patches=16,
        )

    @classmethod
    def quality(cls) -> BenchConfig:
        return cls(
            train_steps=3600,
            ablation_steps=3600,
            num_draws=8,
            methods=QUALITY_METHODS,
            womd_fit_patches_per_scene=8,
        )


def _without_gate(method: mm.LearnedMethod) -> mm.LearnedMethod:
    """The same model with its gate off, and so its end stage (which acts where the gate opens);
    the regression twin's keeps its ``:regression`` suffix."""
    twin = ":regression" if method.name.endswith(":regression") else ""
    name = method.name.removesuffix(twin).removesuffix("+ends")
    name = name.removesuffix("+gate") if name.endswith("+gate") else f"{name}:no-gate"
    return replace(
        method, name=name + twin, scene_gate=False, end_stage=False, spread_calibrator=False, view=True
    )


def _without_ends(method: mm.LearnedMethod) -> mm.LearnedMethod:
    name = method.name.removesuffix("+ends") if method.name.endswith("+ends") else f"{method.name}:no-ends"
    return replace(method, name=name, end_stage=False, spread_calibrator=False, view=True)


def _scores_spread(method: mm.LearnedMethod) -> bool:
    """Whether :func:`evaluate` gives ``method`` a spread row: the diffusion-trained refiners only."""
    return not method.regression


def _spread_stage(
    model, method, train, online, joint, cfg: BenchConfig, progress, calibration: PatchSet | None = None
) -> None:
    """Fit the spread of a method with a trust head to the trained model (``cfg.spread_steps``),
    then its spread calibrator, if it has one, on ``calibration`` (:func:`_fit_patches`; default
    ``train``).

    A method without a spread row (:func:`_scores_spread`: the regression twin) skips it; the stage
    never changes a choice.
    """
    if method.trust and cfg.spread_steps and _scores_spread(method):
        lr = cfg.lr * mm.SPREAD_LR_FACTOR
        steps, frac = cfg.spread_steps, cfg.deterministic_fraction
        mm.fit_spread(
            model, method, train, online, joint, steps, cfg.batch_size, lr, cfg.seed + 1, progress, frac
        )
    if method.spread_calibrator and _scores_spread(method):  # last: it reads every other stage's output
        mm.fit_calibrator(model, method, train if calibration is None else calibration, cfg.seed + 3)


def _progress():
    try:
        from tqdm.auto import tqdm
    except ImportError:  # progress bars are a nicety of the [bench] extra
        return None
    return tqdm


def choose_t_trunc(patches: PatchSet, seed: int) -> tuple[int, float]:
    """First step whose noise reaches the training online maps' RMS latent error at severity 1."""
    sim = simulate(patches, 1.0, seed=seed, false_positive_rate=0.0)
    n = patches.gt.shape[1]
    err = (sim.online[:, :n] - patches.gt)[sim.joint] / np.asarray(mm.CODEC_SCALE)
    rms = float(np.sqrt((err**2).mean()))
    return NoiseSchedule().timestep_for_noise(rms), rms


def _conditions():
    return [(s, "all") for s in SEVERITIES] + [(1.0, c) for c in COMPONENTS]


def _learned_settings(method: mm.LearnedMethod, t_trunc: int, component: str):
    """Refine settings scored under one condition.

    The whole grid (deterministic and noised starts at 1, 2 and t_trunc steps) on the severity
    sweep with all components; the default setting (deterministic, 1 step) for each component
    alone, where the question is only whether the refiner does harm. The ablation, and a gated
    refiner scored with its gate off (the question there is only what the gate changes), have one
    setting.
    """
    if method.regression or component != "all" or method.view:
        return [("deterministic", 1)]
    steps = sorted({1, 2, t_trunc})
    return [(start, k) for start in ("deterministic", "noised") for k in steps]


def evaluate(
    split: str, patches: PatchSet, models: dict, baselines: dict, t_trunc: int, cfg: BenchConfig, seed: int
):
    """Rows of every method, setting and condition on one evaluation set."""
    rows, progress = [], _progress()
    conditions = _conditions()
    bar = progress(conditions, desc=f"evaluate {split}") if progress else conditions
    for ci, (severity, component) in enumerate(bar):
        sim = simulate(patches, severity, component, seed=seed + 101 * ci)
        base = dict(split=split, severity=severity, component=component)
        args = (patches.gt, patches.mask, sim.joint, sim.online_mask, sim.classes, patches.classes)
        with_ap = (severity, component) in AP_CONDITIONS

        def scored(pred, default_setting=True, args=args, with_ap=with_ap, sim=sim, severity=severity):
            row = score(pred, *args, with_ap=with_ap and default_setting)
            if severity == 0:  # how far a method moves a correct map (m per point)
                n = patches.gt.shape[1]
                moved = np.linalg.norm(pred[:, :n] - sim.online[:, :n], axis=-1)[sim.joint]
                row["moved_clean_m"] = float(moved.mean()) if moved.size else float("nan")
            return row

        rows.append({**base, "method": "identity", "start": None, "steps": None, **scored(sim.online)})
        for name, value in baselines.items():
            smoothed = apply_baseline(name, sim.online, sim.online_mask, value)
            rows.append({**base, "method": name, "start": None, "steps": None, **scored(smoothed)})
        for method, model in models.items():
            for start, k in _learned_settings(method, t_trunc, component):
                refined = mm.refine_set(
                    model, method, patches, sim.online, sim.online_mask, sim.classes, start, k, seed=seed
                )
                row = scored(refined, (start, k) == ("deterministic", 1))
                rows.append({**base, "method": method.name, "start": start, "steps": k, **row})
        if (severity, component) == (1.0, "all"):
            n = patches.gt.shape[1]
            for method, model in models.items():
                if not _scores_spread(method):
                    continue
                inputs = (model, method, patches, sim.online, sim.online_mask, sim.classes)
                if method.trust:  # the head's predicted error of the map refine() returns
                    mean, spread = mm.refine_set(*inputs, "deterministic", 1, seed=seed, with_spread=True)
                else:
                    mean, spread = mm.sample_spread(*inputs, cfg.num_samples, 1, seed=seed)
                err = np.linalg.norm(mean[:, :n] - patches.gt, axis=-1)
                valid = np.broadcast_to(sim.joint[..., None], err.shape)
                cover = coverage(spread[:, :n][valid], err[valid])
                rows.append(
                    {
                        **base,
                        "method": f"{method.name}:spread",
                        "start": "deterministic" if method.trust else "noised",
                        "steps": 1,
                        "spearman": spearman(spread[:, :n][valid], err[valid]),
                        "coverage_1sigma": cover[0],
                        "coverage_2sigma": cover[1],
                        "chamfer_m": None,
                        "l2_m": None,
                        "heading_deg": None,
                        "ap": None,
                    }
                )
    return rows


def run(
    data: Path, out: Path, test_data: Path | None = None, cfg: BenchConfig | None = None, resume: bool = False
) -> dict:
    """The benchmark; with ``resume``, each refiner ``out/models`` holds from a run of the same
    config, ``t_trunc`` and training data is loaded instead of trained (:func:`~mapdiffusion.bench.kept_models.resumed`)."""
    cfg = cfg or BenchConfig()
    out.mkdir(parents=True, exist_ok=True)
    cache = out / "cache"
    started = time.perf_counter()
    torch.manual_seed(cfg.seed)
    refs = discover_scenes(data)
    log.info("train scenes:")
    train = build_patch_set(
        split_scenes(refs, "train", womd=False),  # the named places: the budget was set on them
        cache,
        max_patches_per_scene=cfg.max_train_patches_per_scene,
        seed=cfg.seed,
    )
    womd = _womd_training_scenes(refs) if cfg.womd_train else []
    if womd:
        log.info("WOMD training scenes (%d):", len(womd))
        womd_patches = build_patch_set(
            womd, cache, max_patches_per_scene=cfg.max_womd_patches_per_scene, seed=cfg.seed
        )
        train = concatenate_patch_sets([train, womd_patches])
    fit_patches = _fit_patches(refs, train, cache, cfg)
    log.info("test scenes:")
    test = build_patch_set(
        split_scenes(refs, "test", womd=False),
        cache,
        max_patches_per_scene=cfg.max_test_patches_per_scene,
        seed=cfg.seed,
    )
    extra = None
    if test_data is not None:  # built before any training, so a folder without patches fails fast
        log.info("extra scenes (%s):", test_data)
        extra = build_patch_set(
            discover_scenes(test_data),
            cache,
            max_patches_per_scene=cfg.max_test_patches_per_scene,
            seed=cfg.seed,
        )
    t_trunc, rms = choose_t_trunc(train, cfg.seed)
    log.info("t_trunc = %d (training online maps' RMS latent error %.4f at severity 1)", t_trunc, rms)

    online, joint = training_draws(train, cfg.num_draws, seed=cfg.seed)
    tune_set = train.subset(np.random.default_rng(cfg.seed).permutation(len(train))[: cfg.tune_patches])
    tune = simulate(tune_set, 1.0, seed=cfg.seed + 7, false_positive_rate=0.0)
    n = train.gt.shape[1]
    baselines = {}
    for b in Baseline:
        res = tune_baseline(b, tune.online[:, :n], tune_set.gt, tune.joint)
        baselines[b.value] = res.best_value
        log.info("baseline %s tuned on train: %s = %g", b.value, res.parameter, res.best_value)

    smoothing = mm.choose_smoothing(tune.online[:, :n], tune_set.gt, tune.joint)
    log.info("trust heads' smoothing λ tuned on train: %g", smoothing)
    models, progress, gate_set = {}, _progress(), None
    keep = {  # each refiner is kept once fitted; --resume reloads it where all of these match
        "bench_config": asdict(cfg),
        "t_trunc": t_trunc,
        "training_digest": training_digest(train, online, joint, fit_patches),
    }
    saved, loaded = {}, []

    def kept_or_fitted(method, fit):
        model = resumed(out / "models", method, keep) if resume else None
        if model is not None:
            loaded.append(method.name)
            saved[method.name] = file_name(method)
            return model
        model = fit(method)
        saved.update(save_models({method: model}, out / "models", keep))
        return model

    def fit_refiner(method):
        nonlocal gate_set
        model = mm.build_model(method, t_trunc, cfg.hidden_dim, cfg.depth, smoothing)
        mm.train_model(
            model,
            method,
            train,
            online,
            joint,
            cfg.train_steps,
            cfg.batch_size,
            cfg.lr,
            cfg.seed,
            progress,
            deterministic_fraction=cfg.deterministic_fraction,
        )
        if method.trust and method.scene_gate:  # before the spread stage: it learns the returned map's error
            ends = any(m.end_stage for m in cfg.methods)
            gate_set = gate_set or mm.fit_sets(fit_patches, seed=cfg.seed, ends=ends)
            mm.fit_gate(model, gate_set, cfg.seed)
        _spread_stage(model, method, train, online, joint, cfg, progress, fit_patches)
        return model

    for method in cfg.methods:
        models[method] = kept_or_fitted(method, fit_refiner)
    # the ablation: the best core on a validation draw of the *training* patches, as a plain regressor
    val = simulate(
        train.subset(np.arange(min(128, len(train)))), 1.0, seed=cfg.seed + 13, false_positive_rate=0.0
    )
    val_patches = train.subset(np.arange(min(128, len(train))))
    val_l2 = {}
    for method, model in models.items():
        refined = mm.refine_set(
            model, method, val_patches, val.online, val.online_mask, val.classes, "deterministic", 1
        )
        val_l2[method] = score(
            refined,
            val_patches.gt,
            val_patches.mask,
            val.joint,
            val.online_mask,
            val.classes,
            val_patches.classes,
        )["l2_m"]
    best = min(val_l2, key=val_l2.get)
    log.info(
        "validation L2 (train patches, fresh errors): %s; best: %s",
        {m.name: round(v, 4) for m, v in val_l2.items()},
        best.name,
    )
    ablation = replace(best, name=f"{best.name}:regression", regression=True)

    def fit_twin(ablation):
        model = mm.build_model(ablation, t_trunc, cfg.hidden_dim, cfg.depth, smoothing)
        mm.train_model(
            model,
            ablation,
            train,
            online,
            joint,
            cfg.ablation_steps,
            cfg.batch_size,
            cfg.lr,
            cfg.seed,
            progress,
        )
        if ablation.trust and ablation.scene_gate:  # ``best`` has the same gate, fitted on gate_set
            _copy_fitted_gate(models[best], model)
        _spread_stage(model, ablation, train, online, joint, cfg, progress, fit_patches)
        return model

    models[ablation] = kept_or_fitted(ablation, fit_twin)
    for method in [m for m in models if m.scene_gate]:  # the same model, views
        if method.end_stage and not method.regression:
            models[_without_ends(method)] = models[method]
        # the twin too: with the gate and the stage off, its denoiser's output is what each
        # element the head trusts returns, so diffusion and regression training meet there
        models[_without_gate(method)] = models[method]

    rows = evaluate("test", test, models, baselines, t_trunc, cfg, seed=10_000)
    if extra is not None:
        rows += evaluate("extra", extra, models, baselines, t_trunc, cfg, seed=20_000)

    _figure(out / "refined.png", test, models[best], best, seed=10_000 + 2 * 101)
    result = {
        "config": asdict(cfg),
        "t_trunc": t_trunc,
        "train_rms_latent_error": rms,
        "baseline_parameters": baselines,
        "trust_smoothing": smoothing,
        "best_method": best.name,
        "validation_l2_m": {m.name: v for m, v in val_l2.items()},
        "num_patches": {"train": len(train), "post_training_fits": len(fit_patches), "test": len(test)},
        "models": saved,
        "resumed": loaded,  # loaded from models/, not trained: ``seconds`` leaves their training out
        "seconds": time.perf_counter() - started,
        "rows": rows,
    }
    (out / "results.json").write_text(json.dumps(result, indent=1, default=float))
    return result


def _copy_fitted_gate(donor, model) -> None:
    """Give ``model`` the scene gate and end stage :func:`~mapdiffusion.bench.map_methods.fit_gate` fitted for ``donor``.

    Fitting them again would give the same weights: ``fit_gate`` reads neither denoiser and draws
    every weight afresh from its seed. The copy saves the regression twin that refit (120-300 s).
    """
    model.scene_gate.load_state_dict(donor.scene_gate.state_dict())
    if model.end_stage is not None:
        model.end_stage.load_state_dict(donor.end_stage.state_dict())


def _womd_training_scenes(refs) -> list:
    return [r for r in split_scenes(refs, "train", strict=False) if r.kind == SourceKind.WOMD]


def _fit_patches(refs, train: PatchSet, cache: Path, cfg: BenchConfig) -> PatchSet:
    """What the stages fitted after training (the scene gate, the end stage, the spread
    calibrator) see: the training patches, and with ``cfg.womd_fit_patches_per_scene`` (unless the
    WOMD scenes are in training already) that many patches of each WOMD training scene in ``refs``
    too. The gate and the stage read the online map alone, so more kinds of place cost no
    denoiser training. Fitted on the named places alone, the gate opens on 4-6 % of the correct,
    rotated and bent maps of the WOMD validation scenes, and the refiner's all-components L2 there
    is 1.268 m (online 1.488); fitted with them, 2-3 % and 1.153 m, and the calibrated spread's
    Spearman correlation with the error rises from 0.279 to 0.322 (0.285 to 0.302 at the held-out
    named places; ``docs/benchmarks.md``, session 31)."""
    if not cfg.womd_fit_patches_per_scene or cfg.womd_train or not any(m.scene_gate for m in cfg.methods):
        return train
    womd = _womd_training_scenes(refs)
    if not womd:
        log.info(
            "no WOMD training scenes: the stages after training are fitted on the training patches alone"
        )
        return train
    log.info("WOMD training scenes for the stages fitted after training (%d):", len(womd))
    extra = build_patch_set(womd, cache, max_patches_per_scene=cfg.womd_fit_patches_per_scene, seed=cfg.seed)
    return concatenate_patch_sets([train, extra])


def _figure(path: Path, patches: PatchSet, model, method, seed: int) -> None:
    from mapdiffusion.evaluation.plot import plot_patches

    pick = np.linspace(0, len(patches) - 1, 8).astype(int)
    sub = patches.subset(pick)
    sim = simulate(sub, 1.0, seed=seed)
    refined = mm.refine_set(model, method, sub, sim.online, sim.online_mask, sim.classes, "deterministic", 1)
    plot_patches(
        sub.gt,
        sim.online,
        refined,
        gt_mask=sub.mask,
        online_mask=sim.online_mask,
        refined_mask=sim.online_mask,
        labels=sub.classes,
        class_names=("divider", "boundary", "ped_crossing", "centerline"),
        titles=[str(s) for s in sub.scenes],
        path=path,
    )


def main(args) -> None:
    if args.quick and args.quality:
        raise SystemExit("bench-map: --quick and --quality are exclusive")
    cfg = BenchConfig.quick() if args.quick else BenchConfig.quality() if args.quality else BenchConfig()
    if getattr(args, "womd", False):
        cfg = replace(cfg, womd_train=True)
    test_data = Path(args.test_data) if args.test_data else None
    result = run(Path(args.data), Path(args.out), test_data, cfg, resume=getattr(args, "resume", False))
    print(
        f"t_trunc = {result['t_trunc']}, best learned method (validation): {result['best_method']}, "
        f"{result['seconds']:.0f} s"
    )
    print(format_table(result["rows"], "test"))
    if args.test_data:
        print(format_table(result["rows"], "extra"))
    spreads = [r for r in result["rows"] if "spearman" in r]
    for r in spreads:
        print(
            f"[{r['split']}] {r['method']}: Spearman(spread, error) = {r['spearman']:.3f}, "
            f"coverage 1σ {r['coverage_1sigma']:.3f}, 2σ {r['coverage_2sigma']:.3f}"
        )
    out = Path(args.out)
    print(
        f"wrote {out / 'results.json'}, {out / 'refined.png'} and {len(result['models'])} refiners in {out / 'models'}"
    )
