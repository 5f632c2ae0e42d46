"""``mapdiffusion bench-predict``: does map diffusion make a predictor better on real tracks?

1. Prediction samples from the benchmark's train scenes and its test (or, with ``--validate``,
   validation) scenes (:mod:`mapdiffusion.data.splits`: the named av2 / nuScenes places and the
   WOMD scenes split by scene id): every moving vehicle and cyclist every 0.5 s, 2 s of history and
   a 3 s or 6 s future at 10 Hz (all of it observed), each with its ground-truth map patch and one
   simulated online map (severity 1, seeded). Samples and online maps are cached on disk.
2. Every :class:`~mapdiffusion.bench.predict_methods.Variant` (QCNet-style and VectorNet
   predictors fed no map, the ground-truth map, the online map, or the online map refined by map
   diffusion trained jointly, and the capacity control) is trained on the train samples, once
   per horizon and seed.
3. Each trained model predicts K = 6 modes for every evaluation sample (and, with
   ``--test-data``, for every sample of every scene of that folder, split ``"extra"``); minADE,
   minFDE, MR (2 m), minAHE and minFHE of all samples and of the turning subset
   (:func:`~mapdiffusion.data.prediction.turning`) go to ``results.json``, a table like the
   paper's Table I (mean ± std over seeds, change against the online-map baseline, share of the
   online → ground-truth gap recovered), the map-reliance check (:func:`map_reliance`) and a
   figure of one sample.

Nothing is tuned on the test split: settings are chosen with ``--validate``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mapdiffusion.bench import predict_methods as pm
from mapdiffusion.bench.predict_data import build_prediction_set
from mapdiffusion.data import (
    VEHICLE_TYPES,
    AgentType,
    PatchConfig,
    PoseSampler,
    discover_scenes,
    split_scenes,
)
from mapdiffusion.data.prediction import PredictionConfig, turning
from mapdiffusion.evaluation.prediction_metrics import METRICS

log = logging.getLogger(__name__)


def _quick_variants() -> tuple[pm.Variant, ...]:
    return (
        pm.Variant("qcnet", "none"),
        pm.Variant("qcnet", "gt"),
        pm.Variant("qcnet", "online"),
        pm.Variant("qcnet", "online+diffusion", "pt2pl", "transformer"),
        pm.Variant("vectornet", "gt"),
        pm.Variant("vectornet", "online"),
        pm.Variant("vectornet", "online+diffusion", "-", "transformer"),
    )


AGENT_TYPES = (*VEHICLE_TYPES, AgentType.CYCLIST)
"""Agents a sample is taken of: every moving vehicle, bus, motorcyclist and cyclist."""


@dataclass(frozen=True)
class PredictBenchConfig:
    """Budget of a run on 2 cores (docs/benchmarks.md gives the measured times).

    Args:
        seeds: one trained model per variant, horizon and seed.
        train: how the QCNet-style variants are trained (the map-anchored target decoder: the
            regression decoder did not read the map, docs/benchmarks.md).
        train_vectornet: how the VectorNet variants are trained (a step costs about a fifth; the
            target decoder too).
        stride: steps between the windows of a track (5 = 0.5 s).
        num_points: P, points per map element.
        horizons: future lengths (s) at 10 Hz; each has its own samples and models.
        history_s: history length (s).
        min_speed: an agent is moving when faster than this now (m/s).
        ahead_m, behind_m, side_m: the map crop around the agent (m): ``behind_m`` behind,
            ``ahead_m`` ahead, ``side_m`` to each side. The default is an online mapper's range
            (MapTR's 60 m x 30 m), where the online-map error model is calibrated: its errors grow
            with range, and a crop reaching 110 m ahead would extrapolate them to a mean per-point
            error of 6.7 m.
        max_train_per_scene, max_test_per_scene: a seeded subset of each scene's windows (None: all).
        eval_split: ``"test"``, or ``"val"`` (the WOMD validation scenes) for choosing settings.
        variants: the configurations trained.
    """

    seeds: tuple[int, ...] = (0, 1, 2)
    train: pm.TrainSettings = field(
        default_factory=lambda: pm.TrainSettings(steps=2000, batch_size=32, hidden_dim=64, decoder="targets")
    )
    train_vectornet: pm.TrainSettings = field(
        default_factory=lambda: pm.TrainSettings(steps=2000, batch_size=32, hidden_dim=64, decoder="targets")
    )
    stride: int = 5
    num_points: int = 11
    horizons: tuple[float, ...] = (3.0, 6.0)
    history_s: float = 2.0
    min_speed: float = 1.0
    ahead_m: float = 30.0
    behind_m: float = 30.0
    side_m: float = 15.0
    max_train_per_scene: int | None = None
    max_test_per_scene: int | None = None
    eval_split: str = "test"
    variants: tuple[pm.Variant, ...] = field(default_factory=lambda: tuple(pm.default_variants()))

    def __post_init__(self) -> None:
        if self.eval_split not in ("test", "val"):
            raise ValueError(f"eval_split must be 'test' or 'val', got {self.eval_split!r}")
        if not self.horizons or any(h <= 0 for h in self.horizons):
            raise ValueError(f"horizons must be positive lengths in s, got {self.horizons}")

    def settings(self, variant: pm.Variant) -> pm.TrainSettings:
        """The training settings of a variant's predictor."""
        return self.train_vectornet if variant.predictor == "vectornet" else self.train

    @classmethod
    def reliance(cls, **overrides) -> PredictBenchConfig:
        """The map-reliance run alone: every predictor fed no map, the ground truth and the online map."""
        return cls(
            **{"variants": tuple(v for v in pm.default_variants() if v.map in pm.BASELINE_MAPS), **overrides}
        )

    @classmethod
    def quick(cls, **overrides) -> PredictBenchConfig:
        base = dict(
            seeds=(0,),
            train=pm.TrainSettings(steps=150, decoder="targets"),
            train_vectornet=pm.TrainSettings(steps=150, decoder="targets"),
            horizons=(3.0,),
            max_train_per_scene=20,
            max_test_per_scene=10,
            variants=_quick_variants(),
        )
        return cls(**{**base, **overrides})


def _progress():
    try:
        from tqdm.auto import tqdm
    except ImportError:  # progress bars are a nicety of the [bench] extra
        return None
    return tqdm


def prediction_config(
    cfg: PredictBenchConfig, max_per_scene: int | None, horizon: float | None = None
) -> PredictionConfig:
    """The samples a run takes at one horizon (s; the first of ``cfg.horizons`` when None)."""
    horizon = cfg.horizons[0] if horizon is None else horizon
    future = int(round(10 * horizon))
    return PredictionConfig(
        history_steps=int(round(10 * cfg.history_s)),
        future_steps=future,
        min_future=future,
        patch=PatchConfig(
            x_range=(-cfg.behind_m, cfg.ahead_m),
            y_range=(-cfg.side_m, cfg.side_m),
            num_points=cfg.num_points,
        ),
        sampler=PoseSampler(stride=cfg.stride, min_speed=cfg.min_speed, agent_types=AGENT_TYPES),
        max_per_scene=max_per_scene,
    )


def _split_refs(refs, split: str, data: Path):
    chosen = split_scenes(refs, split, strict=split != "val")
    if not chosen:
        raise ValueError(f"data {data}: no scenes of split {split!r}")
    return chosen


def run(
    data: Path,
    out: Path,
    test_data: Path | None = None,
    cfg: PredictBenchConfig | None = None,
    cache: Path | None = None,
) -> dict:
    """Build the samples, train every variant and seed, score them; writes ``out/results.json``.

    ``cache`` holds the samples and online maps (``out/cache`` when None): runs that share the
    sample settings can share it, so per-seed processes build the samples once.
    """
    cfg = cfg or PredictBenchConfig()
    out.mkdir(parents=True, exist_ok=True)
    cache = out / "cache" if cache is None else Path(cache)
    started = time.perf_counter()
    refs = discover_scenes(data)
    extra_refs = None
    if test_data is not None:
        extra_refs = discover_scenes(test_data) if Path(test_data).is_dir() else []
        if not extra_refs:
            raise ValueError(
                f"test_data {test_data}: no scenes found (expected the layout of ../shared/data)"
            )
    train_refs, eval_refs = _split_refs(refs, "train", data), _split_refs(refs, cfg.eval_split, data)
    rows, timing, counts, online_error, shown, fallback = [], [], {}, {}, None, None
    progress = _progress()
    for horizon in cfg.horizons:
        log.info("horizon %.1f s, train scenes:", horizon)
        train = build_prediction_set(
            train_refs, prediction_config(cfg, cfg.max_train_per_scene, horizon), cache, seed=0
        )
        evals = {}
        log.info("%s scenes:", cfg.eval_split)
        test_cfg = prediction_config(cfg, cfg.max_test_per_scene, horizon)
        evals[cfg.eval_split] = build_prediction_set(eval_refs, test_cfg, cache, seed=10_000)
        if extra_refs is not None:
            log.info("extra scenes (%s):", test_data)
            evals["extra"] = build_prediction_set(extra_refs, test_cfg, cache, seed=20_000)
        subsets = {k: {"all": np.ones(len(v), bool), "turning": turning(v.samples)} for k, v in evals.items()}
        counts[str(horizon)] = {
            "train": len(train),
            **{k: {name: int(m.sum()) for name, m in sub.items()} for k, sub in subsets.items()},
        }
        online_error[str(horizon)] = {
            k: float(np.linalg.norm(v.online - v.samples.gt, axis=-1)[v.online_mask].mean())
            for k, v in {"train": train, **evals}.items()
        }
        runs = [(v, s) for v in cfg.variants for s in cfg.seeds]
        bar = progress(runs, desc=f"bench-predict {horizon:g} s") if progress else runs
        for variant, seed in bar:
            settings = cfg.settings(variant)
            model = pm.build(variant, train, settings, seed)
            info = pm.train(model, train, settings, seed, progress)
            timing.append({"name": variant.name, "seed": seed, "horizon": horizon, **info})
            for split, pset in evals.items():
                for subset, metrics in pm.evaluate(model, pset, subsets[split]).items():
                    rows.append(
                        {
                            "predictor": variant.predictor,
                            "map": variant.map,
                            "stage": variant.stage,
                            "core": variant.core,
                            "seed": seed,
                            **{m: metrics[m] for m in METRICS},
                            "split": split,
                            "horizon": horizon,
                            "subset": subset,
                        }
                    )
            if shown is None and seed == cfg.seeds[0] and _shows_refined_points(variant):
                shown = model  # the first such variant draws the figure
                _figure(out / "prediction.png", evals[cfg.eval_split], shown)
            elif fallback is None and seed == cfg.seeds[0] and variant.map == "gt":
                fallback = (model, evals[cfg.eval_split])
    if shown is None and fallback is not None:  # no refiner in the run: the ground-truth host
        _figure(out / "prediction.png", fallback[1], fallback[0])
    result = {
        "config": {**asdict(cfg), "variants": [v.name for v in cfg.variants]},
        "num_samples": counts,
        "online_error_m": online_error,
        "seconds": time.perf_counter() - started,
        "timing": timing,
        "rows": rows,
    }
    (out / "results.json").write_text(json.dumps(result, indent=1, default=float))
    return result


SAMPLE_FIELDS = (
    "train",
    "train_vectornet",
    "stride",
    "num_points",
    "history_s",
    "min_speed",
    "ahead_m",
    "behind_m",
    "side_m",
    "max_train_per_scene",
    "max_test_per_scene",
    "eval_split",
)
"""Config fields that runs must share to be merged: the samples and the training, not the
variants, seeds or horizons each run took."""


def merge_results(folders: list[Path], out: Path) -> dict:
    """One ``results.json`` from the runs in ``folders`` (each with its own ``results.json``),
    such as one process per seed or per variant; written to ``out/results.json``.

    Raises:
        ValueError: a folder without results, runs whose samples or training differ, or the
            same row (variant, seed, split, horizon, subset) in two runs.
    """
    if not folders:
        raise ValueError("folders: give at least one run folder to merge")
    results = []
    for folder in folders:
        path = Path(folder) / "results.json"
        if not path.is_file():
            raise ValueError(f"folders: {folder} has no results.json")
        results.append(json.loads(path.read_text()))
    first = results[0]["config"]
    for folder, res in zip(folders[1:], results[1:]):
        differ = [k for k in SAMPLE_FIELDS if res["config"].get(k) != first.get(k)]
        if differ:
            raise ValueError(f"folders: {folder} was run with other {', '.join(differ)} than {folders[0]}")
    rows, seen, counts, online_error = [], set(), {}, {}
    for folder, res in zip(folders, results):
        for r in res["rows"]:
            key = (*_key(r), r["seed"], r["split"], r.get("horizon"), r.get("subset", "all"))
            if key in seen:
                raise ValueError(f"folders: {folder} repeats the row {key}")
            seen.add(key)
            rows.append(r)
        counts.update(res["num_samples"])
        online_error.update(res["online_error_m"])
    configs = [r["config"] for r in results]
    merged = {
        "config": {
            **first,
            "seeds": sorted({s for c in configs for s in c["seeds"]}),
            "horizons": sorted({h for c in configs for h in c["horizons"]}),
            "variants": list(dict.fromkeys(v for c in configs for v in c["variants"])),
        },
        "merged_from": [str(f) for f in folders],
        "num_samples": counts,
        "online_error_m": online_error,
        "seconds": sum(r["seconds"] for r in results),
        "timing": [t for r in results for t in r["timing"]],
        "rows": rows,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(merged, indent=1, default=float))
    return merged


# ---------------------------------------------------------------------- report
def _key(row: dict) -> tuple:
    return (row["predictor"], row["map"], row["stage"], row["core"])


def _selected(rows: list[dict], split: str, horizon: float | None, subset: str) -> list[dict]:
    return [
        r
        for r in rows
        if r["split"] == split
        and r.get("subset", "all") == subset
        and (horizon is None or r.get("horizon") == horizon)
    ]


def summarize(rows: list[dict], split: str, horizon: float | None = None, subset: str = "all") -> list[dict]:
    """Mean and std over seeds of every configuration, with the change against the online map.

    ``change`` (%) and ``gap`` (the share of the online → ground-truth gap recovered, only where
    the ground truth is better) are given for every refined map.
    """
    groups: dict[tuple, list[dict]] = {}
    for r in _selected(rows, split, horizon, subset):
        groups.setdefault(_key(r), []).append(r)
    out = []
    for key, rs in groups.items():
        entry = {"key": key, "seeds": len(rs)}
        for m in METRICS:
            values = np.array([r[m] for r in rs], float)
            entry[m] = (float(values.mean()), float(values.std()))
        out.append(entry)
    by_key = {e["key"]: e for e in out}
    for e in out:
        predictor = e["key"][0]
        online = by_key.get((predictor, "online", "-", "-"))
        gt = by_key.get((predictor, "gt", "-", "-"))
        if online is None or e["key"][1] not in pm.REFINED:
            continue
        e["change"] = {m: 100 * (e[m][0] - online[m][0]) / online[m][0] for m in METRICS if online[m][0]}
        if gt is not None:  # only where the ground-truth map is better: otherwise there is no gap
            e["gap"] = {
                m: (online[m][0] - e[m][0]) / (online[m][0] - gt[m][0])
                for m in METRICS
                if online[m][0] - gt[m][0] > 1e-9
            }
    return out


RELIANCE_METRICS = ("minFDE", "MR")


def map_reliance(rows: list[dict], split: str, horizon: float | None = None, subset: str = "all") -> dict:
    """Does the predictor read the map? Per predictor and metric, the ground-truth map's margin
    over no map and over the online map, in units of the seed spread of the difference
    (``sqrt(std_a² + std_b²)``); ``ok`` when both margins exceed 2 on minFDE and on MR. With one
    seed (or no spread at all) the margin in spreads is NaN and reliance is not shown.
    """
    by_key = {e["key"]: e for e in summarize(rows, split, horizon, subset)}
    out = {}
    for predictor in pm.PREDICTORS:
        gt = by_key.get((predictor, "gt", "-", "-"))
        if gt is None:
            continue
        entry, ok = {}, True
        for other in ("none", "online"):
            ref = by_key.get((predictor, other, "-", "-"))
            if ref is None:
                ok = False
                continue
            for m in RELIANCE_METRICS:
                spread = float(np.hypot(gt[m][1], ref[m][1]))
                margin = ref[m][0] - gt[m][0]
                # one seed has no spread to measure the margin in: undecided, never shown
                several = min(gt["seeds"], ref["seeds"]) >= 2
                sigmas = margin / spread if several and spread > 0 else float("nan")
                entry[f"{m} vs {other}"] = {"margin": margin, "sigmas": float(sigmas)}
                ok &= bool(sigmas > 2.0)
        out[predictor] = {**entry, "ok": ok}
    return out


def format_table(rows: list[dict], split: str, horizon: float | None = None, subset: str = "all") -> str:
    """The paper's Table I layout: one line per configuration, mean ± std over seeds."""
    entries = summarize(rows, split, horizon, subset)
    head = f"{'predictor':10s} {'map':17s} {'stage':6s} {'core':11s}" + "".join(
        f" {m + (' (deg)' if 'H' in m else ' (m)' if m != 'MR' else ''):>17s}" for m in METRICS
    )
    where = f"[{split}" + (f", {horizon:g} s" if horizon is not None else "") + f", {subset}]"
    lines = [
        f"{where} mean ± std over seeds; Δ% against the online map; gap = share of online→GT gap recovered",
        head,
    ]
    for e in entries:
        p, mp, st, core = e["key"]
        cells = "".join(f" {e[m][0]:8.3f} ± {e[m][1]:6.3f}" for m in METRICS)
        lines.append(f"{p:10s} {mp:17s} {st:6s} {core:11s}{cells}")
        if "change" in e:
            ch = "".join(f" {e['change'].get(m, float('nan')):+16.1f}%" for m in METRICS)
            lines.append(f"{'':10s} {'  Δ% vs online':17s} {'':6s} {'':11s}{ch}")
        if "gap" in e:
            gap = "".join(f" {e['gap'][m]:17.2f}" if m in e["gap"] else f" {'—':>17s}" for m in METRICS)
            lines.append(f"{'':10s} {'  gap recovered':17s} {'':6s} {'':11s}{gap}")
    for predictor, rel in map_reliance(rows, split, horizon, subset).items():
        cells = ", ".join(
            f"{k} {v['margin']:+.3f} ({v['sigmas']:+.1f}σ)" for k, v in rel.items() if k != "ok"
        )
        verdict = "reads the map" if rel["ok"] else "map reliance NOT shown"
        lines.append(f"map reliance, {predictor}: {verdict}: ground truth better by {cells}")
    return "\n".join(lines)


def _shows_refined_points(variant: pm.Variant) -> bool:
    """Variants whose refinement is a map in metres (QCNet's cart stage, VectorNet's vectors)."""
    if variant.map not in pm.REFINED:
        return False
    return variant.predictor == "vectornet" or variant.stage in ("cart", "all")


def _refined_polylines(model: pm.Trained, inputs: dict) -> list[np.ndarray]:
    """The refined map of a one-sample batch as polylines (m)."""
    if model.variant.predictor == "vectornet":
        rows = model.refiner.refine_vectors(
            inputs["map_vectors"], inputs["map_polyline_index"], inputs["map_polyline_batch"]
        ).numpy()
        poly = inputs["map_polyline_index"].numpy()
        return [np.vstack([rows[poly == p, :2], rows[poly == p][-1:, 2:4]]) for p in np.unique(poly)]
    data = inputs["map_data"]
    refined = model.refiner.stage_rows(data, "cart").refined[:, :2].numpy()
    point, polygon = data["map_point", "to", "map_polygon"]["edge_index"].numpy()
    return [refined[np.sort(point[polygon == p])] for p in np.unique(polygon)]


def _figure(path: Path, pset, model: pm.Trained) -> None:
    """One test sample: ground-truth, online and refined maps, history, future and the K modes."""
    import torch

    from mapdiffusion._optional import require

    plt = require("matplotlib.pyplot", "bench")
    s = pset.samples
    turn = np.abs(s.future_heading[:, -1]) * s.future_mask[:, -1]
    i = int(np.argmax(turn))  # the sample that turns most: where the map matters
    inputs, _ = model.inputs(pset, np.array([i]))
    with torch.no_grad():
        modes = model.predict(inputs).trajectories[0].numpy()
        refined = _refined_polylines(model, inputs) if model.refiner is not None else []
    fig, ax = plt.subplots(figsize=(9, 5))
    for k, n in enumerate(np.flatnonzero(s.gt_mask[i])):
        ax.plot(*s.gt[i, n].T, color="0.2", lw=1.5, label="ground-truth map" if k == 0 else None)
    for k, n in enumerate(np.flatnonzero(pset.online_mask[i])):
        ax.plot(
            *pset.online[i, n].T, color="tab:red", lw=1, alpha=0.7, label="online map" if k == 0 else None
        )
    for k, pts in enumerate(refined):
        ax.plot(*pts.T, color="tab:blue", lw=1, alpha=0.8, label="refined map" if k == 0 else None)
    ax.plot(*s.history[i].T, color="k", lw=2.5, label="history")
    ax.plot(*s.future[i][s.future_mask[i]].T, color="tab:green", lw=2.5, label="future")
    for k, m in enumerate(modes):
        ax.plot(*m.T, color="tab:orange", lw=1.2, ls="--", label="predicted modes" if k == 0 else None)
    ax.set_aspect("equal")
    ax.set_title(f"{s.scenes[i]}: {model.variant.name}")
    ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _print_tables(result: dict, splits: list[str]) -> None:
    for horizon in result["config"]["horizons"]:
        for split in splits:
            for subset in ("all", "turning"):
                print(format_table(result["rows"], split, horizon, subset) + "\n")


def main(args) -> None:
    if getattr(args, "merge", None):
        result = merge_results([Path(f) for f in args.merge], Path(args.out))
        splits = sorted({r["split"] for r in result["rows"]}, key=lambda s: s == "extra")
        _print_tables(result, splits)
        print(f"merged {len(args.merge)} runs into {Path(args.out) / 'results.json'}")
        return
    if not args.data:
        raise SystemExit("bench-predict: --data is required (unless --merge)")
    overrides = {"eval_split": "val"} if getattr(args, "validate", False) else {}
    if getattr(args, "reliance", False):
        overrides["variants"] = PredictBenchConfig.reliance().variants
    if getattr(args, "variants", None):
        try:
            overrides["variants"] = tuple(pm.Variant.parse(v) for v in args.variants)
        except ValueError as e:
            raise SystemExit(f"bench-predict: --variants: {e}") from None
    for flag in ("horizons", "seeds"):
        if getattr(args, flag, None):
            overrides[flag] = tuple(getattr(args, flag))
    try:
        cfg = PredictBenchConfig.quick(**overrides) if args.quick else PredictBenchConfig(**overrides)
    except ValueError as e:
        raise SystemExit(f"bench-predict: {e}") from None
    cache = Path(args.cache) if getattr(args, "cache", None) else None
    result = run(
        Path(args.data), Path(args.out), Path(args.test_data) if args.test_data else None, cfg, cache
    )
    print(f"samples: {result['num_samples']}")
    print(f"online-map error (m): {result['online_error_m']}, {result['seconds']:.0f} s")
    _print_tables(result, [cfg.eval_split] + (["extra"] if args.test_data else []))
    print(f"wrote {Path(args.out) / 'results.json'} and {Path(args.out) / 'prediction.png'}")
