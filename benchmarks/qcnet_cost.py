"""What the QCNet adapter's refiners cost on whole Argoverse 2 log maps, as ratios to the bare encoder.

The reference :class:`~mapdiffusion.models.QCNetMapEncoder` is built at upstream's Argoverse 2
hyperparameters (hidden 128, 64 frequency bands, one layer, 8 heads of 16, ``pl2pl_radius`` 150 m,
dropout 0.1, ``input_dim`` 2, 50 historical steps). Each whole log map of the Argoverse 2 sensor
logs under ``../shared/data`` (every element of :func:`~mapdiffusion.data.read_av2_map`, through
:func:`~mapdiffusion.models.map_to_heterodata`) is one scene; its online map is the ground truth
moved by a per-element offset (0.3 m) and per-point noise (0.05 m), stored beside it
(:func:`~mapdiffusion.adapters.qcnet.with_ground_truth`). For every refiner set (``new``: what
:func:`~mapdiffusion.adapters.qcnet.default_diffusion` builds now; ``old`` with ``--old``: the
defaults before issue 15, :data:`OLD_DEFAULTS`) and every stage set (pt2pl, cart, pl2pl, all
three), a deep copy of the encoder is wrapped with one refinement step, its refiners' weights moved
off their identity start, and three things are timed:

* ``eval``: ``encoder(data)`` in eval mode, no grad;
* ``train``: forward + backward in train mode, the sum of the encoder's outputs as the host loss;
* ``train+diff``: the same plus :meth:`~mapdiffusion.adapters.qcnet.QCNetMapDiffusion.diffusion_loss`.

Each is a ratio to the unwrapped encoder (``eval`` to its eval forward, the two training steps to
its training step), timed back to back with it: in every repeat each (variant, mode) runs right
after (or, every other repeat, right before) the bare encoder in the same mode, so a change in the
machine's speed between calls (this VM's varies by tens of percent over seconds) falls on both
sides of the ratio. The table gives the median ratio over repeats. ``diff adds`` is the median
``train+diff`` ratio over the median ``train`` ratio. The ``fastest`` columns divide the fastest
wrapped call by the fastest bare one (over every bare call of the mode, so the bare side has more
chances to be fast and the ratio leans high): under a noise that only ever adds time, the least
disturbed call is the closest to the intrinsic cost. At 1 and 2 threads
(``torch.set_num_threads``)::

    python benchmarks/qcnet_cost.py [--repeats 5] [--old] [--out runs/qcnet_cost.json]
    python benchmarks/qcnet_cost.py --stages pl2pl all --one-pass   # the row groups on and off
    python benchmarks/qcnet_cost.py --stages pl2pl all --inducing 0 4  # pl2pl's set attention, full / 4 tokens
    python benchmarks/qcnet_cost.py --quick          # smoke test: one map, 1 thread, 1 repeat
    python benchmarks/qcnet_cost.py --quality map predict --predict-quick --seeds 0 1 2
    python benchmarks/qcnet_cost.py --quality map --map-refiners new new+tangent --work runs/q
    python benchmarks/qcnet_cost.py --quality predict --predict-quick --predict-stages pl2pl all
        --predict-without-old --inducing 0   # (one command) pl2pl's 8 tokens against the full attention

``--quality`` trains the old and the new defaults side by side on the two benchmarks' data and
protocols: ``map``, bench-map's default run with one learned method, the cart stage's refiner
(:data:`MAP_REFINERS`) on the map benchmark's Cartesian patches, every seed of ``--seeds`` (a run
already in ``--work`` with the same config is read back); ``predict``, bench-predict's
QCNet-style rows for every stage (``--predict-quick``: its quick budget). The tables give the
default setting of each on the test split. Without the data folder the script says so and exits.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch_geometric.data import Batch, HeteroData

from mapdiffusion.adapters.qcnet import STAGES, default_diffusion, with_ground_truth, wrap_map_encoder
from mapdiffusion.adapters.qcnet_stages import CART_SMOOTHING, DEFAULT_DENOISERS, TRAINING_DEFAULTS
from mapdiffusion.denoisers import transformer
from mapdiffusion.models import QCNetMapEncoder
from mapdiffusion.models.map_heterodata import map_to_heterodata

HOST = dict(
    dataset="argoverse_v2",
    input_dim=2,
    hidden_dim=128,
    num_historical_steps=50,
    pl2pl_radius=150.0,
    num_freq_bands=64,
    num_layers=1,
    num_heads=8,
    head_dim=16,
    dropout=0.1,
)
"""Upstream QCNet's map encoder for Argoverse 2 (its ``QCNet`` defaults and AV2 config)."""

OLD_DEFAULTS: dict[str, dict[str, object]] = {
    stage: dict(core="transformer", hidden_dim=64, depth=2, num_heads=4) for stage in STAGES
}
"""What ``default_diffusion`` built before issue 15: the Transformer core at ``DenoiserConfig``'s
defaults (hidden 64, depth 2, 4 heads) for every stage."""

NEW_DEFAULTS: dict[str, dict[str, object]] = {stage: {} for stage in STAGES}
"""``default_diffusion``'s own defaults, whatever they are when the script runs."""

STAGE_SETS = (("pt2pl",), ("cart",), ("pl2pl",), STAGES)
ONE_PASS = "new, one pass"
"""``--one-pass``: the new defaults with the Transformer's row groups turned off
(:func:`~mapdiffusion.denoisers.transformer.row_buckets`), the padded pass it had before."""


def inducing_name(m: int) -> str:
    """The name of ``--inducing m``'s refiner set (0: the full attention)."""
    return "new, pl2pl full attention" if m == 0 else f"new, pl2pl {m} inducing"


TARGETS = {"pt2pl": 1.15, "cart": 1.15, "pl2pl": 1.30, "all": 1.50}
"""Issue 15: the most one refinement step may cost, eval forward, as a ratio to the bare encoder."""
DIFFUSION_TARGET = 1.50
"""Issue 15: the most the diffusion loss may add to a (wrapped) training step, as a ratio."""
OFFSET_M, JITTER_M = 0.3, 0.05


def stage_name(stages: tuple[str, ...]) -> str:
    return "all" if set(stages) == set(STAGES) else "+".join(stages)


def data_root(given: Path | None) -> Path:
    if given is not None:
        return given
    default = Path(__file__).resolve().parents[2] / "shared" / "data"
    return Path(os.environ.get("MAPDIFFUSION_DATA", default))


def log_maps(root: Path, count: int, seed: int = 0) -> list[tuple[str, HeteroData]]:
    """The whole maps of the first ``count`` Argoverse 2 sensor logs under ``root``: online map
    (the ground truth moved) with the ground truth stored beside it."""
    from mapdiffusion.data import discover_scenes

    refs = [r for r in discover_scenes(root) if r.name.startswith("av2-sensor")][:count]
    if len(refs) < count:
        raise FileNotFoundError(f"{count} Argoverse 2 sensor logs needed under {root}, found {len(refs)}")
    rng = np.random.default_rng(seed)
    out = []
    for ref in refs:
        m = ref.load().map
        elements, classes = list(m.elements), list(m.classes)
        online = [
            e + rng.normal(scale=OFFSET_M, size=(1, 2)) + rng.normal(scale=JITTER_M, size=e.shape)
            for e in elements
        ]
        out.append(
            (
                ref.name,
                with_ground_truth(map_to_heterodata(online, classes), map_to_heterodata(elements, classes)),
            )
        )
    return out


def describe(data: HeteroData, encoder: QCNetMapEncoder) -> dict[str, int]:
    edges, _ = encoder.pl2pl_edges(data, data["map_polygon"].position)
    points = torch.bincount(data["map_point", "to", "map_polygon"].edge_index[1])
    return {
        "polygons": int(data["map_polygon"].num_nodes),
        "points": int(data["map_point"].num_nodes),
        "pl2pl_edges": int(edges.size(1)),
        "longest_polygon_points": int(points.max()),
    }


def build_refiners(
    encoder: QCNetMapEncoder, config: dict[str, dict], stages: tuple[str, ...], fit: HeteroData, seed: int
) -> dict:
    """Refiners for ``stages`` (scales fitted on ``fit``), weights moved off the identity start so
    that they refine (the time does not depend on the weights)."""
    torch.manual_seed(seed)
    models = {s: default_diffusion(s, encoder=encoder, data=fit, **config[s]) for s in stages}
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for model in models.values():
            for p in model.parameters():
                p.add_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * 0.02)
    return models


def _clock(fn: Callable[[], None]) -> float:
    start = time.perf_counter()
    fn()
    return (time.perf_counter() - start) * 1e3


@contextlib.contextmanager
def _one_pass():
    saved, transformer.BUCKET_MAX = transformer.BUCKET_MAX, 1
    try:
        yield
    finally:
        transformer.BUCKET_MAX = saved


def _in_one_pass(fn: Callable[[], None]) -> Callable[[], None]:
    def call():
        with _one_pass():
            fn()

    return call


def _calls(encoder, handle, data, gen):
    params = [*encoder.parameters(), *(handle.parameters() if handle is not None else ())]

    def clear():
        for p in params:
            p.grad = None

    def evaluate():
        encoder.eval()
        with torch.no_grad():
            encoder(data)

    def train(diffusion: bool):
        def step():
            encoder.train()
            out = encoder(data)
            loss = out["x_pt"].sum() + out["x_pl"].sum()
            if diffusion:
                loss = loss + handle.diffusion_loss(data, gen)
            loss.backward()

        return step

    calls = {"eval": evaluate, "train": train(False)}
    if handle is not None:
        calls["train+diff"] = train(True)
    return clear, calls


def time_map(
    name: str,
    data: HeteroData,
    encoder: QCNetMapEncoder,
    configs: dict[str, dict],
    fit: HeteroData,
    stage_sets,
    threads: int,
    repeats: int,
) -> list[dict]:
    """Every (config, stage set, mode) against the bare encoder on one map, each timed back to back with it."""
    torch.set_num_threads(threads)
    gen = torch.Generator().manual_seed(0)
    variants = [("bare", "-", None, encoder)]
    for cname, config in configs.items():
        for stages in stage_sets:
            host = copy.deepcopy(encoder)
            handle = wrap_map_encoder(host, build_refiners(host, config, stages, fit, 1), stages=stages)
            variants.append((cname, stage_name(stages), handle, host))
    bare_clear, bare_calls = _calls(encoder, None, data, gen)
    jobs = []  # (variant key, mode, clear, fn)
    for cname, sname, handle, host in variants[1:]:
        clear, calls = _calls(host, handle, data, gen)
        if cname == ONE_PASS:
            calls = {mode: _in_one_pass(fn) for mode, fn in calls.items()}
        jobs += [((cname, sname), mode, clear, fn) for mode, fn in calls.items()]
    for _, _, clear, fn in jobs:  # warm-up (and the once-per-stage scale check)
        clear()
        fn()
    for fn in bare_calls.values():
        bare_clear()
        fn()
    bare = {"eval": [], "train": []}
    ratios: dict[tuple, list[float]] = {(key, mode): [] for key, mode, _, _ in jobs}
    times: dict[tuple, list[float]] = {(key, mode): [] for key, mode, _, _ in jobs}
    for r in range(repeats):
        shift = (r * 7) % len(jobs)
        for key, mode, clear, fn in jobs[shift:] + jobs[:shift]:
            reference = bare_calls["eval" if mode == "eval" else "train"]
            order = (
                ((bare_clear, reference), (clear, fn))
                if r % 2 == 0
                else ((clear, fn), (bare_clear, reference))
            )
            measured = []
            for c, f in order:
                c()
                measured.append(_clock(f))
            base, wrapped = measured if r % 2 == 0 else measured[::-1]
            bare["eval" if mode == "eval" else "train"].append(base)
            ratios[(key, mode)].append(wrapped / base)
            times[(key, mode)].append(wrapped)
    for _, _, clear, _ in jobs:
        clear()
    bare_clear()
    rows = [
        {
            "map": name,
            "threads": threads,
            "config": "bare",
            "stages": "-",
            "eval_ms": statistics.median(bare["eval"]),
            "train_ms": statistics.median(bare["train"]),
        }
    ]

    for cname, sname, handle, _ in variants[1:]:
        t = {mode: times[((cname, sname), mode)] for mode in ("eval", "train", "train+diff")}
        x = {mode: statistics.median(ratios[((cname, sname), mode)]) for mode in t}
        base = {mode: min(bare["eval" if mode == "eval" else "train"]) for mode in t}
        fastest = {mode: min(t[mode]) / base[mode] for mode in t}  # the least disturbed call of each
        rows.append(
            {
                "map": name,
                "threads": threads,
                "config": cname,
                "stages": sname,
                "eval_ms": statistics.median(t["eval"]),
                "train_ms": statistics.median(t["train"]),
                "train_diff_ms": statistics.median(t["train+diff"]),
                "eval_x": x["eval"],
                "train_x": x["train"],
                "train_diff_x": x["train+diff"],
                "diff_adds_x": x["train+diff"] / x["train"],
                "eval_min_x": fastest["eval"],
                "train_min_x": fastest["train"],
                "diff_adds_min_x": fastest["train+diff"] / fastest["train"],
                "refiner_parameters": sum(p.numel() for p in handle.parameters()),
            }
        )
        handle.remove()
    return rows


def _mark(value: float, limit: float | None) -> str:
    return f"{value:.2f}" + ("" if limit is None or value <= limit else " ✗")


def cost_table(rows: list[dict]) -> str:
    lines = [
        "| threads | map | refiners | stages | eval × | train × | train+diff × | diff adds × | eval ms | train+diff ms "
        "| eval × (fastest) | train × (fastest) | diff adds × (fastest) |",
        "|---:|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if r["config"] == "bare":
            lines.append(
                f"| {r['threads']} | {r['map']} | bare encoder | - | 1 | 1 | | | {r['eval_ms']:.0f} | "
                f"{r['train_ms']:.0f} (train) | | | |"
            )
            continue
        target = TARGETS[r["stages"]]
        lines.append(
            f"| {r['threads']} | {r['map']} | {r['config']} | {r['stages']} | "
            f"{_mark(r['eval_x'], target)} | {_mark(r['train_x'], target)} | {r['train_diff_x']:.2f} | "
            f"{_mark(r['diff_adds_x'], DIFFUSION_TARGET)} | {r['eval_ms']:.0f} | {r['train_diff_ms']:.0f} | "
            f"{_mark(r['eval_min_x'], target)} | {_mark(r['train_min_x'], target)} | "
            f"{_mark(r['diff_adds_min_x'], DIFFUSION_TARGET)} |"
        )
    return "\n".join(lines)


def resolved(encoder: QCNetMapEncoder, configs: dict[str, dict], fit: HeteroData) -> dict:
    """The denoiser each config builds per stage (JSON)."""
    out = {}
    for cname, config in configs.items():
        out[cname] = {}
        for s in STAGES:
            d = default_diffusion(s, encoder=encoder, data=fit, **config[s]).config.denoiser
            out[cname][s] = {
                k: v
                for k, v in d.to_dict().items()
                if k in ("kind", "hidden_dim", "depth", "num_heads", "channel_mult", "set_inducing")
            }
    return out


def run_cost(args, maps: list[tuple[str, HeteroData]]) -> dict:
    torch.manual_seed(0)
    encoder = QCNetMapEncoder(**HOST)
    fit = Batch.from_data_list([d for _, d in maps])
    configs = {"old": OLD_DEFAULTS, "new": NEW_DEFAULTS} if args.old else {"new": NEW_DEFAULTS}
    if args.one_pass:
        configs[ONE_PASS] = NEW_DEFAULTS
    for m in args.inducing or ():
        configs[inducing_name(m)] = {**NEW_DEFAULTS, "pl2pl": {"set_inducing": m}}
    stage_sets = [s for s in STAGE_SETS if stage_name(s) in args.stages]
    threads = (1,) if args.quick else tuple(args.threads)
    repeats = 1 if args.quick else args.repeats
    info = {
        "torch": torch.__version__,
        "machine": platform.machine(),
        "load_average_before": os.getloadavg(),
        "repeats": repeats,
        "host": HOST,
        "maps": {name: describe(d, encoder) for name, d in maps},
        "refiners": resolved(encoder, configs, fit),
    }
    print(f"torch {info['torch']}; maps: {json.dumps(info['maps'])}")
    print(f"refiners: {json.dumps(info['refiners'])}")
    rows = []
    start = time.perf_counter()
    for t in threads:
        for name, data in maps:
            load = os.getloadavg()[0]
            rows += time_map(name, data, encoder, configs, fit, stage_sets, t, repeats)
            print(
                f"  {name}, {t} thread(s): done ({time.perf_counter() - start:.0f} s; load average "
                f"{load:.2f} before, {os.getloadavg()[0]:.2f} after)",
                flush=True,
            )
            if args.out is not None:  # what is done survives an interrupted run
                args.out.parent.mkdir(parents=True, exist_ok=True)
                args.out.write_text(
                    json.dumps({**info, "rows": rows, "partial": True}, indent=2, default=str)
                )
    info["load_average_after"] = os.getloadavg()
    print(
        f"\nmedian over {repeats} repeats of back-to-back ratios; load average before {info['load_average_before'][0]:.2f}, "
        f"after {info['load_average_after'][0]:.2f}; ✗: above issue 15's target "
        f"(eval and train: pt2pl, cart {TARGETS['pt2pl']}, pl2pl {TARGETS['pl2pl']}, all {TARGETS['all']}; "
        f"diff adds {DIFFUSION_TARGET})\n"
    )
    print(cost_table(rows))
    return {**info, "rows": rows}


# --------------------------------------------------------------------------- quality

_OLD = OLD_DEFAULTS["cart"]
_NEW = DEFAULT_DENOISERS["cart"]
_START = TRAINING_DEFAULTS["cart"]["deterministic_fraction"]
MAP_REFINERS = {
    "old": (_OLD["core"], _OLD["hidden_dim"], _OLD["depth"], 0.0, None, 0.0),
    "new": (_NEW["kind"], _NEW["hidden_dim"], _NEW["depth"], 0.0, None, 0.0),
    "new+tangent": (_NEW["kind"], _NEW["hidden_dim"], _NEW["depth"], 1.0, None, 0.0),
    "new+start": (_NEW["kind"], _NEW["hidden_dim"], _NEW["depth"], 0.0, _START, 0.0),
    "new+tangent+start": (_NEW["kind"], _NEW["hidden_dim"], _NEW["depth"], 1.0, _START, 0.0),
    "default": (
        _NEW["kind"],
        _NEW["hidden_dim"],
        _NEW["depth"],
        TRAINING_DEFAULTS["cart"]["tangent_weight"],
        _START,
        CART_SMOOTHING,
    ),
}
"""The map benchmark's refiner (``mapdiffusion.bench.map_bench``: Cartesian codec, 4 heads) as the
cart stage's old and new default denoiser, trained and built as named: ``+tangent`` with the
tangent term of ``MapDiffusion.loss`` (weight 1), ``+start`` with the cart stage's share of
deterministic starts (:data:`TRAINING_DEFAULTS`) instead of bench-map's 0.5; ``default`` is the
cart refiner as the adapter now builds and trains it: ``+tangent+start`` with the learned
smoothing step (:data:`CART_SMOOTHING`). (core, hidden, depth, tangent_weight,
deterministic_fraction or None for ``BenchConfig``'s, smoothing). ``--map-refiners`` picks some."""

PREDICT_COLUMNS = ("minADE", "minFDE", "MR")


def _map_rows(result: dict, name: str) -> list[dict]:
    """The default setting (deterministic start, 1 step) of the learned refiner and of its
    regression twin, and the online map, on every condition of the test split."""
    out = []
    for r in result["rows"]:
        if r["split"] != "test":
            continue
        learned = r["method"] in (name, f"{name}:regression") and (r["start"], r["steps"]) == (
            "deterministic",
            1,
        )
        if learned or r["method"] == "identity":
            out.append(r)
    return out


def _finished(folder: Path, cfg) -> dict | None:
    """The results of an earlier bench-map run in ``folder`` made with exactly ``cfg`` (the
    benchmark is deterministic given its config), or None."""
    from dataclasses import asdict

    from mapdiffusion.bench.map_methods import LearnedMethod

    path = folder / "results.json"
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    stored = dict(result.get("config", {}))
    defaults = asdict(LearnedMethod("", ""))  # fields added since the run was written
    stored["methods"] = [{**defaults, **m} for m in stored.get("methods", [])]
    return result if stored == json.loads(json.dumps(asdict(cfg))) else None


def run_map_quality(
    root: Path,
    out: Path,
    seeds: tuple[int, ...] = (0,),
    quick: bool = False,
    names: tuple[str, ...] | None = None,
) -> dict:
    """bench-map's default run (``quick``: its quick run), once with each default of ``names``
    (:data:`MAP_REFINERS`, all by default) as its one learned method, for every seed
    (``BenchConfig.seed``: the patches' draws, the training and the scoring noise). A run whose
    folder already holds its results (same config) is read, not run again."""
    from dataclasses import replace

    from mapdiffusion.bench import map_bench as mb
    from mapdiffusion.bench.map_methods import LearnedMethod

    names = tuple(dict.fromkeys(("old", *(names or MAP_REFINERS))))  # the table compares with old
    results = {name: {"method": MAP_REFINERS[name][0], "runs": {}, "seconds": 0.0} for name in names}
    for seed in seeds:  # seeds outermost: a run stopped early still holds paired seeds
        for name in names:
            core, hidden, depth, tangent, start, smoothing = MAP_REFINERS[name]
            method = LearnedMethod(core, core, tangent_weight=tangent, smoothing=smoothing)
            base = mb.BenchConfig.quick() if quick else mb.BenchConfig()
            cfg = replace(base, methods=(method,), hidden_dim=hidden, depth=depth, seed=seed)
            if start is not None:
                cfg = replace(cfg, deterministic_fraction=start)
            folder = out / "map" / f"{name}_seed{seed}"
            result = _finished(folder, cfg)
            started = time.perf_counter()
            reused = result is not None
            if not reused:
                result = mb.run(root, folder, cfg=cfg)
            seconds = time.perf_counter() - started
            results[name]["runs"][seed] = _map_rows(result, core)
            results[name]["seconds"] += seconds
            print(
                f"  bench-map, {name} ({core}, hidden {hidden}, depth {depth}, tangent {tangent:g}, "
                f"deterministic starts {cfg.deterministic_fraction:g}, smoothing {smoothing:g}), seed {seed}: "
                + ("read from its folder" if reused else f"{seconds:.0f} s"),
                flush=True,
            )
        (out / "map" / "quality.json").write_text(json.dumps(results, indent=2, default=str))
    return results


def _over_seeds(runs: dict, key: tuple, field: str) -> tuple[float, float] | None:
    """Mean and population std of ``field`` over the seeds' rows keyed (method, severity, component)."""
    values = [
        r[field]
        for rows in runs.values()
        for r in rows
        if (r["method"], r["severity"], r["component"]) == key and field in r
    ]
    if not values:
        return None
    return statistics.fmean(values), statistics.pstdev(values)


def map_quality_table(results: dict) -> str:
    """Every default against the old one on every test condition, mean ± std over seeds, and
    the difference in units of the two seed spreads combined (``Δ/σ``: how far apart they are
    against run-to-run noise)."""
    others = [name for name in results if name != "old"]
    lines = [
        "bench-map test split, default setting (deterministic start, 1 step), mean ± std over seeds "
        f"{sorted(results['old']['runs'])}; moved: severity 0, m per point; "
        "Δ/σ: (x − old) / sqrt(σ_old² + σ_x²)",
        "| condition | metric | online | old | " + " | ".join(f"{n} | Δ/σ" for n in others) + " |",
        "|---|---|---:|---:|" + "---:|---:|" * len(others),
    ]
    conditions = sorted(
        {(r["severity"], r["component"]) for rows in results["old"]["runs"].values() for r in rows}
    )
    fmt = lambda v: "" if v is None else f"{v[0]:.3f} ± {v[1]:.3f}"  # noqa: E731

    def z(x, old):
        spread = (old[1] ** 2 + x[1] ** 2) ** 0.5
        return f"{(x[0] - old[0]) / spread:+.1f}" if spread > 0 else ""

    for twin in ("", ":regression"):
        for severity, component in conditions:
            for field in ("l2_m", "chamfer_m", "heading_deg", "moved_clean_m"):
                on = _over_seeds(results["old"]["runs"], ("identity", severity, component), field)
                old, *xs = (
                    _over_seeds(results[n]["runs"], (results[n]["method"] + twin, severity, component), field)
                    for n in ["old", *others]
                )
                if old is None or any(x is None for x in xs):
                    continue
                cells = " | ".join(f"{fmt(x)} | {z(x, old)}" for x in xs)
                lines.append(
                    f"| {severity:g} {component}{twin} | {field} | {fmt(on)} | {fmt(old)} | {cells} |"
                )
    return "\n".join(lines)


PREDICT_STAGES = ("pt2pl", "cart", "pl2pl", "all")


@contextlib.contextmanager
def _pl2pl_inducing(m: int | None):
    """``default_diffusion``'s pl2pl refiner with ``set_inducing = m`` while the block runs (None:
    unchanged), for the bench-predict runs of ``--inducing``."""
    entry = DEFAULT_DENOISERS["pl2pl"]
    saved = dict(entry)
    if m is not None:
        entry["set_inducing"] = m
    try:
        yield
    finally:
        entry.clear()
        entry.update(saved)


def run_predict_quality(
    root: Path,
    out: Path,
    seeds: tuple[int, ...],
    horizon: float,
    quick: bool = False,
    stages: tuple[str, ...] = PREDICT_STAGES,
    inducing: tuple[int, ...] = (),
    old: bool = True,
) -> dict:
    """bench-predict's QCNet-style rows, the refiners at the old and at the new defaults.

    Old: every stage the Transformer at hidden 64, depth 2, 4 heads (``DenoiserConfig``'s
    defaults, what ``default_diffusion`` built before issue 15), with the online and ground-truth
    rows. New: ``default_diffusion``'s own defaults (``TrainSettings(refiner_sizes="library")``).
    For each ``m`` of ``inducing``, the new defaults with pl2pl's ``set_inducing = m`` (0: the full
    attention). Everything else is bench-predict's default training.
    """
    from dataclasses import replace

    from mapdiffusion.bench import predict_bench as pb
    from mapdiffusion.bench import predict_methods as pm

    base = pb.PredictBenchConfig.quick() if quick else pb.PredictBenchConfig()
    library = replace(base.train, refiner_sizes="library")
    new_variants = [
        pm.Variant("qcnet", "online+diffusion", s, "transformer" if s == "pl2pl" else "unet1d")
        for s in stages
    ]
    runs: dict[str, tuple] = {}
    if old:
        runs["old"] = (
            replace(
                base.train,
                refiner_hidden_dim=_OLD["hidden_dim"],
                refiner_depth=_OLD["depth"],
                refiner_heads=_OLD["num_heads"],
            ),
            [pm.Variant("qcnet", "online"), pm.Variant("qcnet", "gt")]
            + [pm.Variant("qcnet", "online+diffusion", s, "transformer") for s in stages],
            None,
        )
    runs["new"] = (library, new_variants, None)
    for m in inducing:
        runs[inducing_name(m)] = (library, new_variants, m)
    results = {}
    for name, (settings, variants, m) in runs.items():
        cfg = replace(base, seeds=tuple(seeds), horizons=(horizon,), train=settings, variants=tuple(variants))
        started = time.perf_counter()
        folder = name.replace(", ", "_").replace(" ", "_")
        with _pl2pl_inducing(m):
            result = pb.run(root, out / "predict" / folder, cfg=cfg)
        rows = [r for r in result["rows"] if r["split"] == "test"]
        results[name] = {"rows": rows, "seconds": time.perf_counter() - started}
        print(f"  bench-predict, {name}: {results[name]['seconds']:.0f} s", flush=True)
    return results


def predict_quality_table(results: dict) -> str:
    """Mean ± std over seeds of every run in ``results`` side by side (baselines from ``old``)."""

    def stats(rows, stage, subset):
        picked = [r for r in rows if r["stage"] == stage and r["subset"] == subset]
        return (
            {
                m: (statistics.fmean(r[m] for r in picked), statistics.pstdev(r[m] for r in picked))
                for m in PREDICT_COLUMNS
            }
            if picked
            else None
        )

    names = list(results)
    lines = [
        "bench-predict test split, QCNet-style host, mean ± std over seeds",
        "| subset | map | stage | " + " | ".join(f"{n} {m}" for m in PREDICT_COLUMNS for n in names) + " |",
        "|---|---|---|" + "---:|" * len(PREDICT_COLUMNS) * len(names),
    ]
    fmt = lambda v: "" if v is None else f"{v[0]:.3f} ± {v[1]:.3f}"  # noqa: E731
    stages = [st for st in PREDICT_STAGES if any(r["stage"] == st for n in names for r in results[n]["rows"])]
    keys = [(mp, "-") for mp in ("online", "gt")] + [("online+diffusion", st) for st in stages]
    for subset in ("all", "turning"):
        for mp, stage in keys:
            got = {n: stats([r for r in results[n]["rows"] if r["map"] == mp], stage, subset) for n in names}
            if any(got.values()):  # the baselines sit in the column of the run that trained them (old)
                cells = " | ".join(fmt(got[n] and got[n][m]) for m in PREDICT_COLUMNS for n in names)
                lines.append(f"| {subset} | {mp} | {stage} | {cells} |")
    return "\n".join(lines)


def run_quality(args, root: Path) -> dict:
    out = args.work or Path("runs") / "qcnet_cost_quality"
    print(f"data {root}; work folder {out}")
    results = {}
    if "map" in args.quality:
        results["map"] = run_map_quality(root, out, tuple(args.seeds), args.quick, args.map_refiners)
    if "predict" in args.quality:
        quick = args.quick or args.predict_quick
        results["predict"] = run_predict_quality(
            root,
            out,
            tuple(args.seeds),
            args.horizon,
            quick,
            stages=tuple(args.predict_stages),
            inducing=tuple(args.inducing or ()),
            old=not args.predict_without_old,
        )
    print()
    if "map" in results:
        print(map_quality_table(results["map"]) + "\n")
    if "predict" in results:
        print(predict_quality_table(results["predict"]))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="the shared data folder")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--old", action="store_true", help="also time the defaults before issue 15")
    parser.add_argument("--quick", action="store_true", help="smoke test: one map, 1 thread, 1 repeat")
    parser.add_argument(
        "--stages",
        nargs="+",
        choices=[stage_name(s) for s in STAGE_SETS],
        default=[stage_name(s) for s in STAGE_SETS],
        help="only these stage sets",
    )
    parser.add_argument(
        "--inducing",
        type=int,
        nargs="+",
        metavar="M",
        help="also time (and, with --quality predict, train) the new defaults with pl2pl's set "
        "attention through M inducing tokens (0: the full attention)",
    )
    parser.add_argument(
        "--one-pass",
        action="store_true",
        help="also time the new defaults with the Transformer's row groups off (its padded pass)",
    )
    parser.add_argument(
        "--quality",
        nargs="+",
        choices=["map", "predict"],
        default=None,
        help="old against new defaults, trained: bench-map's and bench-predict's numbers",
    )
    parser.add_argument(
        "--map-refiners",
        nargs="+",
        choices=list(MAP_REFINERS),
        default=None,
        help="--quality map: these (with old)",
    )
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=[0, 1, 2], help="--quality: seeds of both benchmarks"
    )
    parser.add_argument(
        "--predict-quick", action="store_true", help="--quality predict: bench-predict's quick budget"
    )
    parser.add_argument(
        "--predict-stages",
        nargs="+",
        choices=PREDICT_STAGES,
        default=list(PREDICT_STAGES),
        help="--quality predict: only these stages' refiner rows",
    )
    parser.add_argument(
        "--predict-without-old",
        action="store_true",
        help="--quality predict: skip the old defaults' run (and its online and ground-truth rows)",
    )
    parser.add_argument("--horizon", type=float, default=3.0, help="--quality predict: future (s)")
    parser.add_argument("--work", type=Path, default=None, help="--quality: the benchmarks' output folder")
    parser.add_argument("--out", type=Path, default=None, help="JSON file to write the results to")
    args = parser.parse_args()
    root = data_root(args.data)
    if args.quality:
        if not root.is_dir():
            print(f"skipped: no data folder at {root}")
            return
        result = run_quality(args, root)
    else:
        try:  # the data first, so that only a missing folder or reader skips the run
            maps = log_maps(root, 1 if args.quick else 2)
        except (FileNotFoundError, ImportError) as err:
            print(f"skipped: the Argoverse 2 logs are not available ({err})")
            return
        result = run_cost(args, maps)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2, default=str))


if __name__ == "__main__":
    main()
