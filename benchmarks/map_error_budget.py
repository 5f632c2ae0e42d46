"""Where the online map's error comes from: each simulator component removed, or alone.

Simulates severity-1 online maps of the benchmark's *training* places (the test split is never
looked at) with every geometric component, then with each one switched off, then with each one
alone, and prints the per-point L2, Chamfer and heading error against the ground truth. A row
"without X" is what a refiner that removed X perfectly, and touched nothing else, would score: the
ceiling of any method that can undo X and only X. "offset and truncation alone" is the ceiling of a
method that undoes everything a single element shows (its rotation, bend and jitter) but cannot
tell where the element should lie or end.

It then counts where the ground-truth ends lie (:func:`~mapdiffusion.bench.map_data.end_kinds`): on
the crop border, joined to another element's end, or free. An end of the first two kinds is fixed by
the rest of the map, so its truncation is visible to a refiner that reads the other elements.

    python benchmarks/map_error_budget.py --data ../shared/data --out runs/map

About 3 minutes on two cores (the 39 simulations; 2 s to read the patches bench-map cached in ``--out``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mapdiffusion.bench.map_data import build_patch_set, end_kinds
from mapdiffusion.data import ElementClass, discover_scenes, split_scenes
from mapdiffusion.evaluation.metrics import summarize_errors
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map

GEOMETRIC = ("offset", "rotation", "bending", "jitter", "truncation")
KEYS = (("l2", "l2_m"), ("chamfer", "chamfer_m"), ("heading_deg", "heading_deg"))


def error_budget(gt: np.ndarray, mask: np.ndarray, seeds: tuple[int, ...]) -> list[dict]:
    """Mean errors over ``seeds`` of every condition (all, all but one, one alone)."""
    conditions = [("all", GEOMETRIC)]
    conditions += [(f"without {c}", tuple(x for x in GEOMETRIC if x != c)) for c in GEOMETRIC]
    conditions += [("without offset and truncation", ("rotation", "bending", "jitter"))]
    conditions += [(f"{c} alone", (c,)) for c in GEOMETRIC]
    conditions += [("offset and truncation alone", ("offset", "truncation"))]
    rows = []
    for name, components in conditions:
        runs = []
        for seed in seeds:
            online, online_mask, _ = simulate_online_map(
                gt, mask, OnlineErrorConfig(severity=1.0), rng=seed, component=components
            )
            runs.append(summarize_errors(online.astype(np.float32), gt, mask & online_mask))
        rows.append({"condition": name, **{out: float(np.mean([r[k] for r in runs])) for k, out in KEYS}})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True, help="folder of bench-map's patch cache")
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    train = build_patch_set(
        split_scenes(discover_scenes(args.data), "train", womd=False), args.out / "cache", seed=0
    )
    rows = error_budget(train.gt, train.mask, tuple(range(args.seeds)))
    full = rows[0]
    print(f"severity-1 online maps of {len(train)} training patches, mean over {args.seeds} seeds")
    print(f"{'condition':32s} {'L2 m':>7s} {'ΔL2':>7s} {'Chamfer m':>10s} {'ΔCh':>7s} {'heading °':>10s}")
    for r in rows:
        dl2 = 100 * (r["l2_m"] / full["l2_m"] - 1)
        dch = 100 * (r["chamfer_m"] / full["chamfer_m"] - 1)
        print(
            f"{r['condition']:32s} {r['l2_m']:7.3f} {dl2:+6.1f}% {r['chamfer_m']:10.3f} {dch:+6.1f}%"
            f" {r['heading_deg']:10.2f}"
        )
    kinds = end_kinds(train.gt, train.mask)
    ends = []
    print(f"\n{'ground-truth ends':24s} {'ends':>6s} {'on border':>10s} {'joined':>8s} {'free':>6s}")
    for c in ElementClass:
        k = kinds[train.classes == c]
        k = k[k >= 0]
        if len(k):
            share = [float((k == v).mean()) for v in range(3)]
            ends.append(
                {
                    "class": c.name.lower(),
                    "ends": len(k),
                    "border": share[0],
                    "joined": share[1],
                    "free": share[2],
                }
            )
            print(f"{c.name.lower():24s} {len(k):6d} {share[0]:10.1%} {share[1]:8.1%} {share[2]:6.1%}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "error_budget.json").write_text(json.dumps({"rows": rows, "ends": ends}, indent=2))


if __name__ == "__main__":
    main()
