"""``mapdiffusion bench-plan``: the fusion stack as a planner, on real maps, by NAVSIM's metrics.

1. Planning samples (:mod:`mapdiffusion.data.planning`: every moving vehicle as the ego, 2 s of
   history at 10 Hz, 4 s of plan at 0.5 s) from the benchmark's train scenes and its test (or,
   with ``--validate``, validation) scenes, the same splits as the other benchmarks
   (:mod:`mapdiffusion.data.splits`, WOMD included), each with one simulated online map of its
   model crop (severity 1, seeded, as ``bench-predict``). Samples and online maps are cached.
2. The rows: constant velocity; the nearest anchor (the k-means anchor closest to the constant
   velocity plan: what the anchor vocabulary gives with no learning); and the fusion planner
   (:class:`~mapdiffusion.fusion.stack.FusionPlanner`) on the ground-truth map, on the online
   map, on the online map refined by map diffusion (trained jointly: its diffusion loss plus the
   planner's, through the scene graph, whose node features are differentiable in the map), and
   the ablations without the raster, without the graph, without the BEV stand-in, and without
   the diffusion (the regression twin). Each learned row is trained once per seed.
3. The BEV stand-in (there are no camera images): what a camera BEV encoder would see, the
   perceived scene. It is the raster of the *online* map with the agents now, average-pooled to
   2 m cells with Gaussian pixel noise (σ 0.1, seeded per sample), the same for every map row.
4. Every test sample is planned; NC, DAC, DDC, TLC, EP, TTC, LK, HC and EPDMS
   (:mod:`mapdiffusion.evaluation.planning_metrics`, with the simplifications stated there), the
   L2 at 1-4 s and the collision rate (the share of plans with NC below 1) go to
   ``results.json``, a table (mean ± std over seeds) and a figure of one test sample.

Rasters and graphs of the ground-truth and online maps are drawn once per run; only the refined
row draws its map every step. Nothing is tuned on the test split: settings come from
``--validate``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mapdiffusion.bench.predict_data import _cache_key, _load_or_build, online_maps
from mapdiffusion.data import discover_scenes, split_scenes
from mapdiffusion.data.planning import (
    PlanningConfig,
    PlanningSamples,
    concatenate_planning,
    scene_planning_samples,
)
from mapdiffusion.evaluation.planning_metrics import planning_metrics
from mapdiffusion.fusion import PlannerConfig, RasterConfig, Rasteriser, kmeans_anchors
from mapdiffusion.fusion.scene_graph import batch_graphs
from mapdiffusion.fusion.stack import FusionPlanner, scene_graphs, stack_inputs

log = logging.getLogger(__name__)

MAPS = ("gt", "online", "online+diffusion")
BASELINES = ("constant velocity", "nearest anchor")
METRIC_KEYS = (
    "EPDMS",
    "NC",
    "DAC",
    "DDC",
    "EP",
    "TTC",
    "LK",
    "HC",
    "L2@1s",
    "L2@2s",
    "L2@3s",
    "L2@4s",
    "collision",
)
BEV_NOISE = 0.1
BEV_POOL = 4


@dataclass(frozen=True)
class PlanVariant:
    """One learned row: the map it reads and the branches it has."""

    name: str
    map: str = "gt"
    raster: bool = True
    graph: bool = True
    bev: bool = True
    diffusion: bool = True

    def __post_init__(self) -> None:
        if self.map not in MAPS:
            raise ValueError(f"map must be one of {MAPS}, got {self.map!r}")


def default_variants() -> tuple[PlanVariant, ...]:
    return (
        PlanVariant("fusion, gt map"),
        PlanVariant("fusion, online map", map="online"),
        PlanVariant("fusion, online + map diffusion", map="online+diffusion"),
        PlanVariant("no raster", raster=False),
        PlanVariant("no graph", graph=False),
        PlanVariant("no BEV stand-in", bev=False),
        PlanVariant("regression twin", diffusion=False),
    )


@dataclass(frozen=True)
class PlanBenchConfig:
    """Budget of a run on 2 cores.

    Args:
        seeds: one trained model per learned row and seed.
        steps, batch_size, lr: AdamW steps (cosine decay), samples per step, peak rate.
        hidden_dim: width of the fusion's features and of the planner; bev_channels: of ``U``.
        num_anchors: ``K`` k-means anchors of the training ego futures.
        refiner_hidden_dim, diffusion_weight: the map-diffusion refiner's width and loss weight.
        max_scenes: the first scenes of each split (None: all).
        max_per_scene: a seeded subset of each scene's ego poses (None: all).
        eval_split: ``"test"``, or ``"val"`` (the WOMD validation scenes) for choosing settings.
        variants: the learned rows.
    """

    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 500
    batch_size: int = 32
    lr: float = 1e-3
    hidden_dim: int = 32
    bev_channels: int = 16
    num_anchors: int = 20
    refiner_hidden_dim: int = 32
    diffusion_weight: float = 1.0
    max_scenes: int | None = None
    max_per_scene: int | None = None
    eval_split: str = "test"
    variants: tuple[PlanVariant, ...] = field(default_factory=default_variants)

    def __post_init__(self) -> None:
        if self.eval_split not in ("test", "val"):
            raise ValueError(f"eval_split must be 'test' or 'val', got {self.eval_split!r}")

    @classmethod
    def quick(cls, **overrides) -> PlanBenchConfig:
        base = dict(
            seeds=(0,),
            steps=30,
            batch_size=16,
            max_scenes=8,
            max_per_scene=6,
            variants=(
                PlanVariant("fusion, gt map"),
                PlanVariant("fusion, online map", map="online"),
                PlanVariant("fusion, online + map diffusion", map="online+diffusion"),
                PlanVariant("regression twin", diffusion=False),
            ),
        )
        return cls(**{**base, **overrides})


@dataclass
class PlanningSet:
    """Samples with one online map each (``online`` / ``online_mask`` on the ground truth's slots)."""

    samples: PlanningSamples
    online: np.ndarray
    online_mask: np.ndarray

    def __len__(self) -> int:
        return len(self.samples)

    def points(self, source: str) -> tuple[np.ndarray, np.ndarray]:
        if source == "gt":
            return self.samples.gt, self.samples.gt_mask
        return self.online, self.online_mask


def build_planning_set(refs, config: PlanningConfig, cache_dir: Path | None, seed: int) -> PlanningSet:
    """Planning samples of ``refs`` with a simulated online map each; both cached as ``.npz``."""
    key = _cache_key(refs, config, seed)
    fields = tuple(PlanningSamples.__dataclass_fields__)

    def build() -> dict:
        parts = []
        for i, r in enumerate(refs):
            part = scene_planning_samples(r.load(), config, seed=seed + i)
            if part is not None:
                parts.append(part)
        if not parts:
            raise ValueError(f"no planning samples in {len(refs)} scenes")
        return asdict(concatenate_planning(parts))

    path = None if cache_dir is None else Path(cache_dir) / f"planning-{key}.npz"
    samples = PlanningSamples(**_load_or_build(path, build, fields))

    opath = None if cache_dir is None else Path(cache_dir) / f"planning-online-{key}.npz"
    arrays = _load_or_build(
        opath, lambda: online_maps(samples.gt, samples.gt_mask, seed), ("online", "online_mask")
    )
    return PlanningSet(samples, arrays["online"], arrays["online_mask"])


# ---------------------------------------------------------------------- drawn once per run
class Drawn:
    """Rasters (uint8), scene graphs and the BEV stand-in of a set, drawn once per map source."""

    def __init__(self, pset: PlanningSet, seed: int, chunk: int = 64) -> None:
        self.pset, self.rasteriser = pset, Rasteriser()
        self.raster, self.graphs = {}, {}
        s, n = pset.samples, len(pset)
        for source in ("gt", "online"):
            pts, mask = pset.points(source)
            images, graphs = [], []
            for start in range(0, n, chunk):
                idx = np.arange(start, min(start + chunk, n))
                inp = stack_inputs(s, idx, pts, mask, self.rasteriser, graph=False)
                images.append((inp.raster * 255).round().to(torch.uint8))
                graphs += scene_graphs(s, idx, torch.as_tensor(pts[idx]), torch.as_tensor(mask[idx]))
            self.raster[source], self.graphs[source] = torch.cat(images), graphs
        gen = torch.Generator().manual_seed(seed)
        pooled = F.avg_pool2d(self.raster["online"].float() / 255, BEV_POOL)
        self.bev = pooled + BEV_NOISE * torch.randn(pooled.shape, generator=gen)

    def inputs(self, variant: PlanVariant, idx: np.ndarray, refined: torch.Tensor | None = None):
        """The stack's inputs of samples ``idx`` for ``variant`` (``refined``: the refined map of
        those samples, ``(len(idx), N, P, 2)``, for the ``online+diffusion`` row)."""
        s = self.pset.samples
        source = "gt" if variant.map == "gt" else "online"
        pts, mask = self.pset.points(source)
        inp = stack_inputs(s, idx, pts, mask, None, graph=False)
        if variant.raster:
            image = self.raster[source][idx].float() / 255
            if refined is not None:  # the refined map's channels, the cached agent channels
                m = torch.as_tensor(mask[idx])
                cls = torch.as_tensor(s.classes[idx])
                none = torch.zeros(len(idx), 0, 1, 2)
                drawn = self.rasteriser(
                    refined.detach(), m, cls, none, none[..., 0], none[:, :, 0], none[..., 0].bool()
                )
                image = torch.cat([drawn[:, :-2], image[:, -2:]], 1)
            inp.raster = image
        if variant.graph:
            if refined is not None:
                inp.graph = batch_graphs(scene_graphs(s, idx, refined, torch.as_tensor(mask[idx])))
            else:
                inp.graph = batch_graphs([self.graphs[source][i] for i in idx])
        return inp


# ---------------------------------------------------------------------- rows
def constant_velocity(samples: PlanningSamples) -> np.ndarray:
    """``(S, F, 2)`` the ego's last observed velocity held for the plan (log at 10 Hz, plan at 0.5 s)."""
    velocity = samples.ego_history[:, -1] - samples.ego_history[:, -2]  # m per 0.1 s
    f = samples.ego_future.shape[1]
    return velocity[:, None] * 5 * np.arange(1, f + 1)[None, :, None]


def nearest_anchor(anchors: np.ndarray, plans: np.ndarray) -> np.ndarray:
    """The anchor ``(K, F, 2)`` nearest (mean L2) to each of ``plans`` ``(S, F, 2)``."""
    d = np.linalg.norm(plans[:, None] - anchors[None], axis=-1).mean(-1)
    return anchors[d.argmin(1)]


def score(samples: PlanningSamples, plans: np.ndarray) -> dict[str, float]:
    """Mean planning metrics, L2 at 1-4 s and the collision rate of ``plans`` ``(S, F, 2)``."""
    t = torch.as_tensor
    m = planning_metrics(
        t(plans, dtype=torch.float32),
        t(samples.ego_future),
        t(samples.ego_history),
        t(samples.agents_future),
        t(samples.agents_future_heading),
        t(samples.agent_size),
        t(samples.agents_future_mask),
        t(samples.lanes),
        t(samples.lane_mask),
        ego_size=t(samples.ego_size),
        lights=(
            t(samples.light_stop),
            t(samples.light_heading),
            t(samples.light_red),
            t(samples.light_mask),
        ),
    )
    out = {k.upper(): float(v.float().mean()) for k, v in m.items()}
    l2 = np.linalg.norm(plans - samples.ego_future, axis=-1)
    out.update({f"L2@{s}s": float(l2[:, 2 * s - 1].mean()) for s in (1, 2, 3, 4)})
    out["collision"] = float((m["nc"] < 1).float().mean())
    return out


def _refiner(cfg: PlanBenchConfig):
    from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, cartesian

    return MapDiffusion(
        MapDiffusionConfig(
            codec=cartesian((30.0, 30.0)),
            denoiser=DenoiserConfig(
                kind="transformer", hidden_dim=cfg.refiner_hidden_dim, depth=1, num_heads=4, num_classes=4
            ),
        )
    )


class Trained:
    """A learned row after training: the stack and, for the refined row, its refiner."""

    def __init__(self, variant, model, refiner) -> None:
        self.variant, self.model, self.refiner = variant, model, refiner

    def _refined(self, drawn: Drawn, idx: np.ndarray) -> torch.Tensor | None:
        if self.refiner is None:
            return None
        p = drawn.pset
        return self.refiner.refine(
            torch.as_tensor(p.online[idx]),
            element_mask=torch.as_tensor(p.online_mask[idx]),
            element_class=torch.as_tensor(p.samples.classes[idx]).long(),
        ).refined

    @torch.no_grad()
    def plan(self, drawn: Drawn, seed: int, chunk: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """``(S, F, 2)`` the chosen plans and ``(S, K, F, 2)`` every candidate."""
        self.model.eval()
        if self.refiner is not None:
            self.refiner.eval()
        gen = torch.Generator().manual_seed(seed)
        best, every = [], []
        for start in range(0, len(drawn.pset), chunk):
            idx = np.arange(start, min(start + chunk, len(drawn.pset)))
            inp = drawn.inputs(self.variant, idx, self._refined(drawn, idx))
            out = self.model.plan(inp, drawn.bev[idx] if self.variant.bev else None, generator=gen)
            best.append(out.best().numpy())
            every.append(out.trajectories.numpy())
        return np.concatenate(best), np.concatenate(every)


def train(variant: PlanVariant, drawn: Drawn, cfg: PlanBenchConfig, seed: int, progress=None) -> Trained:
    torch.manual_seed(seed)
    s = drawn.pset.samples
    anchors = kmeans_anchors(torch.as_tensor(s.ego_future), cfg.num_anchors, seed=seed)
    planner = PlannerConfig(
        agent_dim=8,
        bev_channels=cfg.bev_channels,
        hidden_dim=cfg.hidden_dim,
        num_anchors=cfg.num_anchors,
        diffusion=variant.diffusion,
    )
    model = FusionPlanner(
        RasterConfig(),
        planner,
        anchors,
        num_points=s.gt.shape[2],
        use_raster=variant.raster,
        use_graph=variant.graph,
        bev_channels=drawn.bev.shape[1] if variant.bev else None,
        hidden_dim=cfg.hidden_dim,
    )
    refiner = _refiner(cfg) if variant.map == "online+diffusion" else None
    params = list(model.parameters()) + (list(refiner.parameters()) if refiner is not None else [])
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps, pct_start=0.1)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    trained = Trained(variant, model, refiner)
    model.train()
    steps = (
        range(cfg.steps) if progress is None else progress(range(cfg.steps), desc=variant.name, leave=False)
    )
    p = drawn.pset
    for _ in steps:
        idx = rng.choice(len(p), min(cfg.batch_size, len(p)), replace=False)
        loss = 0.0
        refined = None
        if refiner is not None:
            online = torch.as_tensor(p.online[idx])
            mask = torch.as_tensor(p.online_mask[idx])
            classes = torch.as_tensor(s.classes[idx]).long()
            loss = cfg.diffusion_weight * refiner.loss(
                online, torch.as_tensor(s.gt[idx]), element_mask=mask, element_class=classes, generator=gen
            )
            refined = refiner.refine(online, element_mask=mask, element_class=classes).refined
        inp = drawn.inputs(variant, idx, refined)
        bev = drawn.bev[idx] if variant.bev else None
        loss = loss + model.loss(inp, torch.as_tensor(s.ego_future[idx]), bev=bev, generator=gen)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 5.0)
        opt.step()
        sched.step()
    return trained


# ---------------------------------------------------------------------- the run
def _progress():
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    return tqdm


def _refs(data: Path, split: str, max_scenes: int | None):
    chosen = split_scenes(discover_scenes(data), split, strict=split != "val")
    if not chosen:
        raise ValueError(f"data {data}: no scenes of split {split!r}")
    return chosen if max_scenes is None else chosen[:max_scenes]


def run(data: Path, out: Path, test_data: Path | None = None, cfg: PlanBenchConfig | None = None) -> dict:
    cfg = cfg or PlanBenchConfig()
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    pcfg = PlanningConfig(max_per_scene=cfg.max_per_scene)
    cache = out / "cache"
    train_set = build_planning_set(_refs(data, "train", cfg.max_scenes), pcfg, cache, seed=0)
    evals = {
        cfg.eval_split: build_planning_set(_refs(data, cfg.eval_split, cfg.max_scenes), pcfg, cache, 10_000)
    }
    if test_data is not None:
        extra = discover_scenes(test_data) if Path(test_data).is_dir() else []
        if not extra:
            raise ValueError(
                f"test_data {test_data}: no scenes found (expected the layout of ../shared/data)"
            )
        evals["extra"] = build_planning_set(extra[: cfg.max_scenes], pcfg, cache, 20_000)
    log.info("%d train samples, %s", len(train_set), {k: len(v) for k, v in evals.items()})
    drawn_train = Drawn(train_set, seed=0)
    drawn_eval = {k: Drawn(v, seed=1) for k, v in evals.items()}
    rows, timing, shown = [], [], None
    anchors = kmeans_anchors(torch.as_tensor(train_set.samples.ego_future), cfg.num_anchors, seed=0).numpy()
    for split, pset in evals.items():
        cv = constant_velocity(pset.samples)
        for name, plans in (("constant velocity", cv), ("nearest anchor", nearest_anchor(anchors, cv))):
            rows.append(
                {"row": name, "seed": None, "split": split, "n": len(pset), **score(pset.samples, plans)}
            )
    progress = _progress()
    for seed in cfg.seeds:
        for variant in cfg.variants:
            t0 = time.perf_counter()
            trained = train(variant, drawn_train, cfg, seed, progress)
            seconds = time.perf_counter() - t0
            timing.append({"row": variant.name, "seed": seed, "train_seconds": round(seconds, 1)})
            for split, drawn in drawn_eval.items():
                plans, _ = trained.plan(drawn, seed)
                rows.append(
                    {
                        "row": variant.name,
                        "seed": seed,
                        "split": split,
                        "n": len(plans),
                        **score(drawn.pset.samples, plans),
                    }
                )
                if shown is None and split == cfg.eval_split and variant.map == "gt":
                    shown = (trained.model.planner.anchors.numpy(), plans)
            log.info("%s seed %d: %.0f s", variant.name, seed, seconds)
    result = {
        "config": {k: v for k, v in asdict(cfg).items() if k != "variants"},
        "variants": [asdict(v) for v in cfg.variants],
        "num_samples": {"train": len(train_set), **{k: len(v) for k, v in evals.items()}},
        "rows": rows,
        "timing": timing,
        "seconds": round(time.perf_counter() - started, 1),
    }
    (out / "results.json").write_text(json.dumps(result, indent=2))
    if shown is not None:
        _figure(evals[cfg.eval_split], *shown, out / "planning.png")
    return result


def format_table(rows: list[dict], split: str, keys: tuple[str, ...] = METRIC_KEYS) -> str:
    """Mean ± std over seeds of every row of ``split``."""
    names = list(dict.fromkeys(r["row"] for r in rows if r["split"] == split))
    lines = ["| row | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name in names:
        got = [r for r in rows if r["split"] == split and r["row"] == name]
        cells = []
        for k in keys:
            v = np.array([r[k] for r in got])
            cells.append(f"{v.mean():.3f}" + (f" ± {v.std(ddof=1):.3f}" if len(v) > 1 else ""))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _figure(pset: PlanningSet, anchors, plans, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib missing (the [bench] extra): no figure")
        return
    s = pset.samples
    i = int(np.argmax(np.linalg.norm(s.ego_future[:, -1], axis=-1) * (np.abs(s.ego_future[:, -1, 1]) + 1)))
    fig, ax = plt.subplots(figsize=(7, 7))
    for k, n in enumerate(np.flatnonzero(s.gt_mask[i])):
        ax.plot(*s.gt[i, n].T[::-1], color="0.6", lw=1, label="map (ground truth)" if k == 0 else None)
    for k, a in enumerate(anchors):
        ax.plot(*a.T[::-1], color="tab:purple", lw=0.6, alpha=0.4, label="anchors" if k == 0 else None)
    now = s.agents_future_mask[i, :, 0]
    ax.scatter(*s.agents_future[i, now, 0].T[::-1], s=25, color="tab:red", label="agents now")
    ax.plot(*s.ego_history[i].T[::-1], color="k", lw=2, label="ego history")
    ax.plot(*s.ego_future[i].T[::-1], color="tab:green", lw=2.5, label="logged future")
    ax.plot(*plans[i].T[::-1], color="tab:orange", lw=2, ls="--", label="chosen plan")
    ax.set_aspect("equal")
    ax.invert_xaxis()  # y to the left, x up: the ego's view
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, ahead)")
    ax.set_title(f"{s.scenes[i]}: fusion planner, ground-truth map")
    ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(args) -> None:
    overrides = {"eval_split": "val"} if getattr(args, "validate", False) else {}
    cfg = PlanBenchConfig.quick(**overrides) if args.quick else PlanBenchConfig(**overrides)
    result = run(Path(args.data), Path(args.out), Path(args.test_data) if args.test_data else None, cfg)
    print(f"samples: {result['num_samples']}, {result['seconds']:.0f} s")
    for split in dict.fromkeys(r["split"] for r in result["rows"]):
        print(f"\n{split}:\n" + format_table(result["rows"], split))
    print(f"wrote {Path(args.out) / 'results.json'} and {Path(args.out) / 'planning.png'}")
