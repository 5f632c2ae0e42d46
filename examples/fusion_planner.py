"""Train the fusion stack (raster + scene graph → U → truncated-diffusion planner) on real scenes.

A couple of minutes on two cores: planning samples from a few Waymo Open Motion training scenes
(the ego is every moving vehicle, 2 s of history, 4 s of plan at 0.5 s), k-means anchors, a short
joint training of the fusion and the planner on the ground-truth map, then the planning metrics
(:mod:`mapdiffusion.evaluation.planning_metrics`, NAVSIM's definitions with the simplifications
stated there) and the L2 at 1-4 s on test scenes, next to constant velocity.

    python examples/fusion_planner.py --data ../shared/data [--scenes 6] [--steps 150]

The numbers are a smoke run of the stack, not a benchmark: ``mapdiffusion bench-plan`` is.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from mapdiffusion.bench.plan_bench import constant_velocity, score
from mapdiffusion.data import discover_scenes, split_scenes
from mapdiffusion.data.planning import PlanningConfig, concatenate_planning, scene_planning_samples
from mapdiffusion.fusion import PlannerConfig, RasterConfig, Rasteriser, kmeans_anchors
from mapdiffusion.fusion.stack import FusionPlanner, stack_inputs


def _samples(refs, count):
    parts = [s for r in refs[:count] if (s := scene_planning_samples(r.load(), PlanningConfig())) is not None]
    return concatenate_planning(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("../shared/data"))
    parser.add_argument("--scenes", type=int, default=6, help="WOMD scenes per split")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batch", type=int, default=16)
    args = parser.parse_args()
    torch.manual_seed(0)
    refs = discover_scenes(args.data)
    womd = lambda split: [r for r in split_scenes(refs, split) if r.name.startswith("womd")]  # noqa: E731
    train, test = _samples(womd("train"), args.scenes), _samples(womd("test"), args.scenes)
    print(f"{len(train)} training and {len(test)} test samples")
    raster = Rasteriser(RasterConfig())
    cfg = PlannerConfig(agent_dim=8, bev_channels=16, hidden_dim=32)
    anchors = kmeans_anchors(torch.as_tensor(train.ego_future), cfg.num_anchors)
    model = FusionPlanner(raster.config, cfg, anchors, num_points=train.gt.shape[2])
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for step in range(args.steps):
        idx = rng.choice(len(train), min(args.batch, len(train)), replace=False)
        inputs = stack_inputs(train, idx, train.gt, train.gt_mask, raster, graph=True)
        loss = model.loss(inputs, torch.as_tensor(train.ego_future[idx]), generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0:
            print(f"step {step}: loss {loss.item():.3f}")
    print(f"trained {args.steps} steps in {time.perf_counter() - start:.0f} s")
    model.eval()
    plans = []
    for s in range(0, len(test), 32):
        idx = np.arange(s, min(s + 32, len(test)))
        inputs = stack_inputs(test, idx, test.gt, test.gt_mask, raster, graph=True)
        plans.append(model.plan(inputs, generator=gen).best().numpy())
    plans = np.concatenate(plans)
    rows = {
        "constant velocity": score(test, constant_velocity(test)),
        "fusion planner (gt map)": score(test, plans),
    }
    keys = list(next(iter(rows.values())))
    print("| method | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for name, row in rows.items():
        print(f"| {name} | " + " | ".join(f"{row[k]:.3f}" for k in keys) + " |")


if __name__ == "__main__":
    torch.set_num_threads(2)
    main()
