"""Micro-benchmark: ``refine()`` latency per scene against one forward pass of the same denoiser.

For each core (1-D U-Net, Transformer), scene size N ∈ {50, 200} elements of P = 20 points and
k ∈ {1, 2, 5, 10} steps, it times ``refine(num_steps=k)`` on one scene and one bare denoiser
forward pass on the same input, so the cost per step is visible: ``refine`` should cost about
``k`` forward passes plus a small overhead for encoding, the sampler and decoding.
"""

from __future__ import annotations

import json
import logging
import statistics
import time
from pathlib import Path

import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig

log = logging.getLogger(__name__)


def _time(fn, repeats: int) -> float:
    """Median wall time (ms) of ``fn()`` over ``repeats`` runs, after one warm-up."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def run(
    sizes: tuple[int, ...] = (50, 200),
    steps: tuple[int, ...] = (1, 2, 5, 10),
    cores: tuple[str, ...] = ("unet1d", "transformer"),
    num_points: int = 20,
    repeats: int = 10,
    hidden_dim: int = 64,
    depth: int = 2,
) -> list[dict]:
    """Measure and return one row per (core, N, steps)."""
    rows = []
    for core in cores:
        torch.manual_seed(0)
        model = MapDiffusion(
            MapDiffusionConfig(
                denoiser=DenoiserConfig(kind=core, hidden_dim=hidden_dim, depth=depth), t_trunc=max(steps)
            )
        ).eval()
        params = sum(p.numel() for p in model.denoiser.parameters())
        for n in sizes:
            online = torch.randn(1, n, num_points, 2) * 10
            t = torch.full((1,), model.truncation.t_trunc)
            z = model.codec.encode(online)
            with torch.no_grad():
                fwd = _time(lambda m=model, z=z, t=t: m.denoiser(z, t), repeats)
                for k in steps:
                    ref = _time(lambda m=model, x=online, k=k: m.refine(x, num_steps=k), repeats)
                    rows.append(
                        {
                            "core": core,
                            "params": params,
                            "N": n,
                            "P": num_points,
                            "steps": k,
                            "forward_ms": fwd,
                            "refine_ms": ref,
                            "refine_per_step_ms": ref / k,
                            "refine_over_forward": ref / fwd,
                        }
                    )
    return rows


def format_table(rows: list[dict]) -> str:
    header = (
        f"{'core':<12}{'N':>5}{'steps':>7}{'forward ms':>12}{'refine ms':>11}{'ms/step':>9}{'refine/fwd':>12}"
    )
    lines = [header, "-" * len(header)]
    for r in rows:
        lines.append(
            f"{r['core']:<12}{r['N']:>5}{r['steps']:>7}{r['forward_ms']:>12.2f}{r['refine_ms']:>11.2f}"
            f"{r['refine_per_step_ms']:>9.2f}{r['refine_over_forward']:>12.2f}"
        )
    return "\n".join(lines)


def main(args) -> None:
    rows = run(repeats=args.repeats)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch of 1 scene, no grad")
    print(format_table(rows))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "latency.json").write_text(json.dumps({"rows": rows}, indent=2))
