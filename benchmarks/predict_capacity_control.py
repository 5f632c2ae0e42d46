"""Is bench-predict's gain map denoising, or only the refiner's extra trainable capacity?

Trains the QCNet-style predictor three ways on the benchmark's train places, three seeds each, and
scores them on the test places (the settings of ``mapdiffusion bench-predict``):

* ``online``: the online map, no refiner;
* ``online+diffusion``: a pt2pl U-Net refiner trained jointly (host loss + diffusion loss);
* ``online+refiner, no diffusion loss``: the same refiner, trained by the host loss alone
  (diffusion weight 0). It has the same parameters and the same gradient path, but it never sees
  the ground-truth map.

    python benchmarks/predict_capacity_control.py --data ../shared/data --out runs/predict

About 8 minutes on two cores (the sample cache of ``--out`` is shared with bench-predict).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import numpy as np

from mapdiffusion.bench import predict_methods as pm
from mapdiffusion.bench.predict_bench import PredictBenchConfig, prediction_config
from mapdiffusion.bench.predict_data import build_prediction_set
from mapdiffusion.data import discover_scenes, split_scenes
from mapdiffusion.evaluation.prediction_metrics import METRICS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True, help="folder of the sample cache")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cfg = PredictBenchConfig()
    refs = discover_scenes(args.data)
    cache = args.out / "cache"
    train = build_prediction_set(split_scenes(refs, "train"), prediction_config(cfg, None), cache, seed=0)
    test = build_prediction_set(
        split_scenes(refs, "test"), prediction_config(cfg, cfg.max_test_per_scene), cache, seed=10_000
    )
    settings = cfg.train
    refined = pm.Variant("qcnet", "online+diffusion", "pt2pl", "unet1d")
    arms = [
        ("online", pm.Variant("qcnet", "online"), settings),
        ("online+diffusion", refined, settings),
        ("online+refiner, no diffusion loss", refined, dataclasses.replace(settings, diffusion_weight=0.0)),
    ]
    results = {}
    for name, variant, arm_settings in arms:
        for seed in cfg.seeds:
            model = pm.build(variant, train, arm_settings, seed)
            pm.train(model, train, arm_settings, seed)
            results.setdefault(name, []).append(pm.evaluate(model, test))
            print(f"{name:36s} seed {seed}: minFDE {results[name][-1]['minFDE']:.3f} m", flush=True)
    print(f"\nQCNet-style predictor, pt2pl U-Net refiner, test places, mean ± std over seeds {cfg.seeds}")
    print(f"{'arm':36s}" + "".join(f"{m:>18s}" for m in METRICS))
    base = {m: np.mean([r[m] for r in results["online"]]) for m in METRICS}
    for name, rs in results.items():
        cells = "".join(
            f"{np.mean([r[m] for r in rs]):9.3f} ± {np.std([r[m] for r in rs]):5.3f} " for m in METRICS
        )
        print(f"{name:36s}{cells}")
        if name != "online":
            change = "".join(
                f"{100 * (np.mean([r[m] for r in rs]) - base[m]) / base[m]:+16.1f}% " for m in METRICS
            )
            print(f"{'  vs online':36s}{change}")


if __name__ == "__main__":
    main()
