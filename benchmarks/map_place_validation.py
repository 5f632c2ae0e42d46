"""Validate bench-map refiners on training places held out from their training (the test split is never read).

bench-map's own validation draws fresh errors on the patches the refiners trained on, so it cannot
see a refiner that learned the training places instead of maps. This script trains on three of the
five training places and scores on the other two (nuScenes 0103 and 0655 by default), under the
conditions that decide issue 3's targets: severity 1 and 0 with all components, and offset,
truncation and jitter alone, at the deterministic start with one step.

    python benchmarks/map_place_validation.py --data ../shared/data --out runs/map \\
        --steps 600 1800 --neighbours 0 8

Each ``(steps, neighbours)`` pair trains one U-Net with bench-map's settings (about 3 minutes per
600 steps on two cores, 50 % more with neighbours). ``--oracle`` adds, after each learned row, the
best a perfect per-element choice between the online element and that row's could score
(:func:`mapdiffusion.bench.map_report.oracle_keep`): what the refinement is worth, apart from the
choice of where to apply it.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from mapdiffusion.bench import map_methods as mm
from mapdiffusion.bench.map_bench import BenchConfig, choose_t_trunc
from mapdiffusion.bench.map_data import build_patch_set, simulate, training_draws
from mapdiffusion.bench.map_report import coverage, oracle_keep, score, spearman
from mapdiffusion.data import discover_scenes, split_scenes
from mapdiffusion.denoisers.trust import smooth_linear
from mapdiffusion.evaluation.baselines import Baseline, apply_baseline, tune_baseline

CONDITIONS = (
    (1.0, "all"),
    (0.0, "all"),
    (1.0, "offset"),
    (1.0, "rotation"),
    (1.0, "bending"),
    (1.0, "jitter"),
    (1.0, "truncation"),
)


def movement_parts(before: np.ndarray, after: np.ndarray, valid: np.ndarray) -> dict:
    """How a refiner moved a map (m, mean over valid points): along or across each element, at its
    two ends or in its middle third, and as a per-element mean shift.

    Shapes:
        before, after ``(B, N, P, 2)``; valid ``(B, N)``.
    """
    d = after - before
    tan = np.gradient(before, axis=2)
    tan /= np.linalg.norm(tan, axis=-1, keepdims=True) + 1e-9
    along = np.abs((d * tan).sum(-1))
    across = np.abs(d[..., 1] * tan[..., 0] - d[..., 0] * tan[..., 1])
    norm = np.linalg.norm(d, axis=-1)
    p = before.shape[2]
    return {
        "along_m": float(along[valid].mean()),
        "across_m": float(across[valid].mean()),
        "ends_m": float(norm[:, :, [0, -1]][valid].mean()),
        "middle_m": float(norm[:, :, p // 3 : p - p // 3][valid].mean()),
        "element_shift_m": float(np.linalg.norm(d.mean(axis=2), axis=-1)[valid].mean()),
    }


def post_smoothed(refined: np.ndarray, valid: np.ndarray, lam: float) -> np.ndarray:
    """``refined`` ``(B, N, P, 2)`` through the smoothing spline of strength ``lam`` (m³) along each
    valid element (``valid`` ``(B, N)``), as the trust head's smoothing candidates are made."""
    x = torch.as_tensor(refined, dtype=torch.float64)
    pm = torch.as_tensor(valid)[..., None].expand(x.shape[:3])
    return smooth_linear(x, pm, lam, "length", (1.0, 1.0)).numpy().astype(refined.dtype)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True, help="folder of bench-map's patch cache")
    parser.add_argument("--hold-out", nargs="+", default=["nuscenes:0103", "nuscenes:0655"])
    parser.add_argument("--steps", nargs="+", type=int, default=[600])
    parser.add_argument("--neighbours", nargs="+", type=int, default=[0])
    parser.add_argument("--core", default="unet1d", choices=["unet1d", "transformer"])
    parser.add_argument("--hidden", type=int, default=BenchConfig.hidden_dim, help="refiner width")
    parser.add_argument("--depth", type=int, default=BenchConfig.depth, help="refiner depth")
    parser.add_argument(
        "--deterministic-fraction",
        type=float,
        default=BenchConfig.deterministic_fraction,
        help="share of training scenes given the deterministic start",
    )
    parser.add_argument("--ends", nargs="+", type=int, default=[0], help="nearest endpoints per point")
    parser.add_argument("--tracks", action="store_true", help="neighbour layers also read agent tracks")
    parser.add_argument("--rotate", type=float, default=0.0, help="rotation augmentation (deg)")
    parser.add_argument("--seed", type=int, default=BenchConfig.seed, help="training draws, weights, batches")
    parser.add_argument("--lr", type=float, default=BenchConfig.lr, help="peak learning rate")
    parser.add_argument("--draws", type=int, default=BenchConfig.num_draws, help="online maps per patch")
    parser.add_argument("--clean", type=float, default=0.1, help="share of clean training draws")
    parser.add_argument("--trust", nargs="+", type=int, default=[0], help="1: with a trust head")
    parser.add_argument(
        "--spread-steps", type=int, default=BenchConfig.spread_steps, help="spread stage (trust; 0: none)"
    )
    parser.add_argument("--tangent", nargs="+", type=float, default=[0.0], help="tangent loss weights")
    parser.add_argument(
        "--smoothing-step", type=float, default=0.0, help="λ (m³) of the learned smoothing step (0: none)"
    )
    parser.add_argument(
        "--post-smooth",
        nargs="+",
        type=int,
        default=[0],
        help="1: the refined map through the smoothing spline of the trust candidates (λ per metre)",
    )
    parser.add_argument("--smooth", nargs="+", type=int, default=[1], help="1: smoothing candidates (trust)")
    parser.add_argument(
        "--geometry", nargs="+", type=int, default=[1], help="1: trust head reads range, length"
    )
    parser.add_argument(
        "--smoothing-unit",
        nargs="+",
        default=["length"],
        choices=["length", "point"],
        help="λ in m³ or per point",
    )
    parser.add_argument(
        "--oracle",
        action="store_true",
        help="after each learned row, its oracle-keep row: per element the nearer of the online element "
        "and the row's (reads the ground truth: the bound of a perfect keep-or-refine choice)",
    )
    args = parser.parse_args()
    cfg = BenchConfig()
    refs = split_scenes(discover_scenes(args.data), "train", womd=False)
    unknown = set(args.hold_out) - {r.name for r in refs}
    if unknown:
        raise SystemExit(f"--hold-out names no training scene: {sorted(unknown)}")
    cache = args.out / "cache"
    train = build_patch_set([r for r in refs if r.name not in args.hold_out], cache, seed=cfg.seed)
    val = build_patch_set([r for r in refs if r.name in args.hold_out], cache, seed=cfg.seed)
    t_trunc, _ = choose_t_trunc(train, cfg.seed)
    online, joint = training_draws(train, args.draws, seed=args.seed, clean_fraction=args.clean)
    sims = {c: simulate(val, *c, seed=500 + i, false_positive_rate=0.0) for i, c in enumerate(CONDITIONS)}
    n = val.gt.shape[1]

    def scored(name, pred):
        out, preds = {}, {}
        for c, sim in sims.items():
            preds[c] = pred(sim)
            r = score(preds[c], val.gt, val.mask, sim.joint, sim.online_mask, sim.classes, val.classes, False)
            out[f"{c[0]:g}/{c[1]}"] = {k: r[k] for k in ("l2_m", "chamfer_m", "heading_deg")}
        clean = sims[(0.0, "all")]
        moved = preds[(0.0, "all")][:, :n]
        out["moved_at_0_m"] = float(np.linalg.norm(moved - clean.online[:, :n], axis=-1)[clean.joint].mean())
        out["movement_at_0"] = movement_parts(clean.online[:, :n], moved, clean.joint)
        return {"method": name, **out}

    rows = [scored("identity", lambda sim: sim.online)]
    tune_set = train.subset(np.arange(min(48, len(train))))
    tune = simulate(tune_set, 1.0, seed=cfg.seed + 7, false_positive_rate=0.0)
    nt = tune_set.gt.shape[1]
    spline = tune_baseline(Baseline.SPLINE, tune.online[:, :nt], tune_set.gt, tune.joint)
    smoothing = {
        u: mm.choose_smoothing(tune.online[:, :nt], tune_set.gt, tune.joint, u) for u in args.smoothing_unit
    }
    print(f"smoothing candidates' λ (tuned on training maps): {smoothing}")
    rows.append(
        scored(
            "smoothing spline",
            lambda sim: apply_baseline("spline", sim.online, sim.online_mask, spline.best_value),
        )
    )
    grid = [
        (steps, k, ends, trust, tangent, smooth, unit, geometry, post)
        for steps in args.steps
        for k in args.neighbours
        for ends in args.ends
        for trust in args.trust
        for tangent in args.tangent
        for smooth in (args.smooth if trust else [0])
        for unit in (args.smoothing_unit if smooth else args.smoothing_unit[:1])
        for geometry in (args.geometry if trust else args.geometry[:1])
        for post in args.post_smooth
        if k or not ends
    ]
    trained: dict = {}  # a post-smoothed row reuses the model trained for its unsmoothed twin
    for steps, k, ends, trust, tangent, smooth, unit, geometry, post in grid:
        name = f"{args.core}/steps={steps}/neighbours={k}" + ("+tracks" if args.tracks and k else "")
        name += f"/ends={ends}" if ends else ""
        name += f"/rotate={args.rotate:g}" if args.rotate else ""
        name += f"/clean={args.clean:g}" if args.clean != 0.1 else ""
        name += f"/draws={args.draws}" if args.draws != cfg.num_draws else ""
        name += f"/lr={args.lr:g}" if args.lr != cfg.lr else ""
        name += f"/seed={args.seed}" if args.seed != cfg.seed else ""
        name += f"/hidden={args.hidden}" if args.hidden != cfg.hidden_dim else ""
        name += f"/depth={args.depth}" if args.depth != cfg.depth else ""
        frac = args.deterministic_fraction
        name += f"/deterministic={frac:g}" if frac != cfg.deterministic_fraction else ""
        name += (f"/trust+smooth({unit})" if smooth else "/trust") if trust else ""
        name += f"/tangent={tangent:g}" if tangent else ""
        name += f"/smoothing-step={args.smoothing_step:g}" if args.smoothing_step else ""
        name += "/no-geometry" if trust and not geometry else ""
        name += (
            f"/spread-steps={args.spread_steps}" if trust and args.spread_steps != cfg.spread_steps else ""
        )
        key = name
        name += f"/post-smooth(λ={smoothing['length']:g} m³)" if post else ""
        method = mm.LearnedMethod(
            name,
            args.core,
            neighbours=k,
            tracks=args.tracks and k > 0,
            ends=ends,
            trust=bool(trust),
            tangent_weight=tangent,
            smoothing=args.smoothing_step,
        )
        if key not in trained:
            torch.manual_seed(args.seed)  # the initial weights, as bench-map seeds them
            model = mm.build_model(
                method,
                t_trunc,
                args.hidden,
                args.depth,
                smoothing[unit] if smooth else 0.0,
                unit,
                bool(geometry),
            )
            start = time.perf_counter()
            mm.train_model(
                model,
                method,
                train,
                online,
                joint,
                steps,
                cfg.batch_size,
                args.lr,
                args.seed,
                deterministic_fraction=args.deterministic_fraction,
                rotation_deg=args.rotate,
            )
            if trust and args.spread_steps:
                lr = args.lr * mm.SPREAD_LR_FACTOR
                mm.fit_spread(
                    model,
                    method,
                    train,
                    online,
                    joint,
                    args.spread_steps,
                    cfg.batch_size,
                    lr,
                    args.seed + 1,
                    deterministic_fraction=args.deterministic_fraction,
                )
            seconds = time.perf_counter() - start
            trained[key] = model, seconds
        model, seconds = trained[key]

        picked: dict = {}  # per condition: shares of each candidate, and (trust) the spread
        outputs: dict = {}  # per condition (id of its simulation): the row's map, for --oracle

        def refined(sim, model=model, method=method, picked=picked, post=post, outputs=outputs):
            choices: list = []
            out = mm.refine_set(
                model,
                method,
                val,
                sim.online,
                sim.online_mask,
                sim.classes,
                "deterministic",
                1,
                with_spread=method.trust,
                choices=choices,
            )
            out, spread = out if method.trust else (out, None)
            if post:
                out = post_smoothed(out, sim.online_mask, smoothing["length"])
            counts = np.bincount(choices, minlength=4) / max(len(choices), 1)
            picked[len(picked)] = ([round(float(c), 3) for c in counts], out, spread)
            outputs[id(sim)] = out
            return out

        row = {**scored(method.name, refined), "train_s": seconds}
        if trust:  # CONDITIONS[0] is severity 1 with every component
            row["choices"] = {f"{c[0]:g}/{c[1]}": picked[i][0] for i, c in enumerate(CONDITIONS)}
            sim, (_, pred, spread) = sims[CONDITIONS[0]], picked[0]
            err = np.linalg.norm(pred[:, :n] - val.gt, axis=-1)
            valid = np.broadcast_to(sim.joint[..., None], err.shape)
            row["spearman"] = spearman(spread[:, :n][valid], err[valid])
            row["coverage_1sigma"], row["coverage_2sigma"] = coverage(spread[:, :n][valid], err[valid])
        rows.append(row)
        if args.oracle:
            rows.append(
                scored(
                    f"{method.name}/oracle-keep",
                    lambda sim, outputs=outputs: oracle_keep(outputs[id(sim)], sim.online, val.gt, sim.joint),
                )
            )
    print(f"train {len(train)} patches, validation {len(val)} patches ({', '.join(args.hold_out)})")
    heads = [f"{c[0]:g}/{c[1]}" for c in CONDITIONS]
    print(f"{'method':36s} " + " ".join(f"{h:>18s}" for h in heads) + "  moved@0")
    print(f"{'':36s} " + " ".join(f"{'L2 / Ch / head':>18s}" for _ in heads))
    for r in rows:
        cells = " ".join(
            f"{r[h]['l2_m']:6.3f}/{r[h]['chamfer_m']:5.3f}/{r[h]['heading_deg']:5.1f}" for h in heads
        )
        print(f"{r['method']:36s} {cells}  {r['moved_at_0_m']:.3f}")
    for r in rows:
        if "spearman" in r:
            print(
                f"{r['method']}: Spearman(spread, error) {r['spearman']:.3f}, coverage 1σ "
                f"{r['coverage_1sigma']:.3f} 2σ {r['coverage_2sigma']:.3f} (severity 1, all)"
            )
    for r in rows:
        if "choices" in r:
            print(f"{r['method']}: choices (online / refined / smoothed online / smoothed refined)")
            print("   " + ", ".join(f"{k} {v}" for k, v in r["choices"].items()))
    print(
        "\nmovement of a correct map (severity 0), m: along / across the element, ends / middle, element shift"
    )
    for r in rows[1:]:
        m = r["movement_at_0"]
        print(
            f"{r['method']:36s} {m['along_m']:.3f} / {m['across_m']:.3f}, {m['ends_m']:.3f} / {m['middle_m']:.3f},"
            f" {m['element_shift_m']:.3f}"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "place_validation.json").write_text(json.dumps({"rows": rows}, indent=2))


if __name__ == "__main__":
    main()
