"""Train a map-diffusion refiner on synthetic roads and show it beats the noisy online map.

Runs in about a minute on two CPU cores, with no data to download:

    python examples/train_synthetic.py

It draws ground-truth patches with :mod:`mapdiffusion.synthetic`, simulates an online mapper's errors
on them (:mod:`mapdiffusion.evaluation.online_errors`, severity 1), trains a 1-D U-Net refiner with
the truncated diffusion loss, and prints the per-point error of the online map and of the refined
map on held-out patches.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
from mapdiffusion.synthetic import synthetic_batch


def make_split(num_scenes: int, seed: int, severity: float):
    """Ground truth, simulated online map, element mask and classes as tensors."""
    gt = synthetic_batch(num_scenes, seed=seed)
    online, online_mask, _ = simulate_online_map(
        gt.points, gt.element_mask, OnlineErrorConfig(severity=severity), rng=seed + 1
    )
    mask = gt.element_mask & online_mask
    classes = np.where(mask, gt.classes, 0)
    as_t = lambda a, dt=torch.float32: torch.as_tensor(np.asarray(a), dtype=dt)  # noqa: E731
    return as_t(gt.points), as_t(online), as_t(mask, torch.bool), as_t(classes, torch.long)


def per_point_error(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
    """Mean Euclidean distance (m) between corresponding points of valid elements."""
    return float((pred - target).norm(dim=-1)[mask].mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600, help="optimiser steps")
    parser.add_argument("--severity", type=float, default=1.0, help="online-mapper error severity")
    parser.add_argument("--core", choices=["unet1d", "transformer"], default="unet1d")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)

    gt, online, mask, classes = make_split(768, seed=args.seed, severity=args.severity)
    gt_te, online_te, mask_te, classes_te = make_split(128, seed=args.seed + 10_000, severity=args.severity)

    model = MapDiffusion(
        MapDiffusionConfig(
            denoiser=DenoiserConfig(kind=args.core, hidden_dim=64, depth=1, num_classes=4),
            t_trunc=10,
        )
    )
    # t_trunc: the noise of the truncated start should match the online map's own error (latent units)
    err_latent = ((model.codec.encode(online) - model.codec.encode(gt))[mask] ** 2).mean().sqrt()
    print(
        f"online-map RMS error {float(err_latent):.4f} (latent units); diffusion noise at "
        f"t_trunc={model.truncation.t_trunc}: {model.noise_scale():.4f}"
    )

    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=args.steps, pct_start=0.1)
    start = time.perf_counter()
    for step in range(1, args.steps + 1):
        idx = torch.randint(0, len(gt), (32,))
        loss = model.loss(online[idx], gt[idx], element_mask=mask[idx], element_class=classes[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0:
            print(f"step {step:4d}  loss {loss.item():.5f}  ({time.perf_counter() - start:.0f} s)")

    model.eval()
    with torch.no_grad():
        refined = model.refine(online_te, element_mask=mask_te, element_class=classes_te).refined
    before = per_point_error(online_te, gt_te, mask_te)
    after = per_point_error(refined, gt_te, mask_te)
    print(f"\nheld-out patches: {len(gt_te)}, elements: {int(mask_te.sum())}")
    print(f"per-point error of the online map : {before:.3f} m")
    print(f"per-point error of the refined map: {after:.3f} m")
    print(
        f"refinement lowers the error by {100 * (before - after) / before:.1f} %"
        f" (training took {time.perf_counter() - start:.0f} s)"
    )


if __name__ == "__main__":
    main()
