"""How long, how wide and how must a prediction host train before it reads the map?

Trains one predictor of ``mapdiffusion bench-predict`` fed no map, the ground-truth map and the
online map, on the benchmark's train scenes (the named places and the WOMD training scenes), and
scores it on the WOMD validation scenes, never on the test split: the runs behind the host budget
of ``bench-predict`` (``docs/benchmarks.md``). One line per run, then the mean ± std over seeds.

    python benchmarks/predict_host_budget.py --data ../shared/data --out runs/predict \\
        --predictor qcnet --steps 2000 --seeds 0,1,2

The sample cache of ``--out`` is bench-predict's. With the ground-truth map, a QCNet-style run of
2000 steps takes about 7 minutes on two cores, a VectorNet run of 2000 steps about 1.5; with no
map, a fifth of that.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
import torch

from mapdiffusion.bench import predict_bench as pb
from mapdiffusion.bench import predict_methods as pm
from mapdiffusion.bench.predict_data import build_prediction_set
from mapdiffusion.data import discover_scenes, split_scenes
from mapdiffusion.data.prediction import turn_ahead, turning


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True, help="folder of the sample cache")
    parser.add_argument("--predictor", choices=pm.PREDICTORS, default="qcnet")
    parser.add_argument("--horizon", type=float, default=3.0, help="future length (s)")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--ema", type=float, default=0.0)
    parser.add_argument("--mirror", action="store_true")
    parser.add_argument("--decoder", choices=("regress", "targets"), default="regress")
    parser.add_argument("--seeds", default="0", help="comma-separated")
    parser.add_argument("--maps", default="none,gt,online", help="comma-separated, of none, gt, online")
    parser.add_argument(
        "--threads", type=int, default=2, help="torch threads (two 1-thread runs share 2 cores)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    cfg = pb.PredictBenchConfig()
    refs = discover_scenes(args.data)
    cache = args.out / "cache"
    pcfg = pb.prediction_config(cfg, None, args.horizon)
    train = build_prediction_set(split_scenes(refs, "train"), pcfg, cache, seed=0)
    val = build_prediction_set(split_scenes(refs, "val", strict=False), pcfg, cache, seed=10_000)
    subsets = {
        "all": np.ones(len(val), bool),
        "turning": turning(val.samples),
        "turn_ahead": turn_ahead(val.samples),
    }
    counts = ", ".join(f"{k} {int(v.sum())}" for k, v in subsets.items())
    print(f"train {len(train)} samples, validation {len(val)} ({counts})")
    settings = pm.TrainSettings(
        steps=args.steps,
        batch_size=args.batch,
        lr=args.lr,
        hidden_dim=args.hidden,
        ema=args.ema,
        mirror=args.mirror,
        decoder=args.decoder,
    )
    print(settings)
    results: dict[str, list[dict]] = {}
    for map_ in args.maps.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            model = pm.build(pm.Variant(args.predictor, map_), train, settings, seed)
            started = time.perf_counter()
            pm.train(model, train, settings, seed)
            out = pm.evaluate(model, val, subsets)
            results.setdefault(map_, []).append(out)
            cells = " | ".join(f"{name} minFDE {m['minFDE']:.3f} MR {m['MR']:.3f}" for name, m in out.items())
            print(f"{map_:7s} seed {seed}: {cells} | {time.perf_counter() - started:.0f} s", flush=True)
    for map_, runs in results.items():
        cells = []
        for name in subsets:
            for metric in ("minFDE", "MR"):
                values = np.array([r[name][metric] for r in runs])
                cells.append(f"{name} {metric} {values.mean():.3f} ± {values.std():.3f}")
        print(f"{map_:7s} " + ", ".join(cells))


if __name__ == "__main__":
    main()
