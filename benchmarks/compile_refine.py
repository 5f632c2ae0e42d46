"""``torch.compile`` against eager for the recommended refiner's ``refine()`` on CPU.

The recommended refiner (README: a Transformer with 8 neighbours, hidden 64, depth 1, a trust head
with smoothing; ``bench.map_methods.build_model`` of the quality run) is built with random weights:
its zero-initialised parameters get small random values and its trust head's choice wider ones, so
that it refines or smooths elements instead of returning the map as it came (the timing does not
depend on the weights). One scene of N elements (P = 20) is refined with ``refine(num_steps=1)``,
no grad, at 1 and 2 threads, in four ways:

* ``refine`` eager, the baseline of every ratio;
* ``refine`` under ``torch.compile``, whose data-dependent input checks split it into graphs;
* :class:`~mapdiffusion.export.RefineProgram` eager, the exported path without those checks;
* ``RefineProgram`` under ``torch.compile(fullgraph=True)``, one graph.

Each compiled variant is compiled afresh for each (N, threads), with static shapes. The compile time
(the first call) is reported apart from the median of ``--repeats`` calls after ``--warmup`` calls.
Every variant's refined map and spread are checked against eager ``refine`` (✗ in the table:
more than ``AGREE_M`` apart):

    python benchmarks/compile_refine.py [--repeats 20] [--out runs/compile_refine.json]
    python benchmarks/compile_refine.py --quick    # smoke test: N = 20, 1 thread, 3 repeats
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from mapdiffusion.bench.map_bench import QUALITY_METHODS
from mapdiffusion.bench.map_methods import build_model
from mapdiffusion.denoisers.trust import CANDIDATES
from mapdiffusion.export import RefineProgram

P, STEPS, T_TRUNC, SMOOTHING, HIDDEN, DEPTH = 20, 1, 11, 1.0, 64, 1
AGREE_M = 1e-4
"""Largest difference (m) from eager ``refine``, in the refined map or the spread, that counts as agreeing."""


def build() -> torch.nn.Module:
    """The recommended refiner with random weights. No parameter is left at exactly zero, and the
    trust head's class embedding and choice layer are widened: with its initial weights it returns
    every element as it came, and the check that the outputs agree would compare the input."""
    torch.manual_seed(0)
    model = build_model(QUALITY_METHODS[0], T_TRUNC, HIDDEN, DEPTH, SMOOTHING).eval()
    with torch.no_grad():
        for p in model.parameters():
            if not p.any():
                p.normal_(0.0, 0.02)
        torch.manual_seed(2)  # a draw whose head keeps, smooths, and refines-and-smooths elements
        model.trust.class_emb.weight.normal_(0.0, 3.0)
        model.trust.choice.weight.normal_(0.0, 1.0)
        model.trust.choice.bias.zero_()
    return model


def scene(n: int):
    g = torch.Generator().manual_seed(n)
    online = torch.randn(1, n, P, 2, generator=g).cumsum(2) * 2
    return online, torch.ones(1, n, dtype=torch.bool), torch.randint(0, 4, (1, n), generator=g)


def timed(fn, warmup: int, repeats: int) -> tuple[float, float, object]:
    """``(first call s, median ms of repeats after warmup, output of the first call)``."""
    start = time.perf_counter()
    out = fn()
    first = time.perf_counter() - start
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return first, statistics.median(times), out


def variants(model, online, mask, cls):
    program = RefineProgram(model, STEPS)
    kwargs = {"element_mask": mask, "element_class": cls, "num_steps": STEPS}
    eager = lambda: model.refine(online, **kwargs)  # noqa: E731
    compiled = torch.compile(model.refine, dynamic=False)
    compiled_program = torch.compile(program, dynamic=False, fullgraph=True)
    both = lambda out: (out.refined, out.spread)  # noqa: E731
    return [
        ("refine (eager)", False, lambda: both(eager())),
        ("refine (torch.compile)", True, lambda: both(compiled(online, **kwargs))),
        ("RefineProgram (eager)", False, lambda: program(online, mask, None, cls)),
        ("RefineProgram (torch.compile)", True, lambda: compiled_program(online, mask, None, cls)),
    ]


def run(sizes, threads, warmup: int, repeats: int) -> list[dict]:
    from torch._dynamo.utils import counters

    model = build()
    rows = []
    for t in threads:
        torch.set_num_threads(t)
        for n in sizes:
            online, mask, cls = scene(n)
            base_ms, reference = None, None
            for name, is_compiled, fn in variants(model, online, mask, cls):
                torch._dynamo.reset()
                counters.clear()
                row = {"variant": name, "N": n, "P": P, "threads": t, "steps": STEPS}
                try:
                    with torch.no_grad():
                        first, ms, (refined, spread) = timed(fn, warmup, repeats)
                except Exception as error:  # report exactly what failed and go on
                    row["error"] = f"{type(error).__name__}: {error}"
                    rows.append(row)
                    print(f"{name} N={n} threads={t} failed: {row['error']}")
                    continue
                if reference is None:
                    base_ms, reference = ms, (refined, spread)
                    with torch.no_grad():
                        choice = model.refine(online, element_mask=mask, element_class=cls).choice
                    row["choices"] = torch.bincount(choice.flatten(), minlength=4).tolist()
                row.update(
                    median_ms=ms,
                    ratio_to_eager=ms / base_ms,
                    compile_s=first if is_compiled else None,
                    max_abs_diff_m=float((refined - reference[0]).abs().max()),
                    max_abs_diff_spread_m=float((spread - reference[1]).abs().max()),
                )
                row["agrees"] = max(row["max_abs_diff_m"], row["max_abs_diff_spread_m"]) <= AGREE_M
                if is_compiled:
                    row["graphs"] = int(counters["stats"]["unique_graphs"])
                    row["graph_breaks"] = int(sum(counters["graph_break"].values()))
                rows.append(row)
    return rows


def table(rows: list[dict]) -> str:
    lines = [
        "| variant | N | threads | compile s | median ms | × eager refine | graphs (breaks) | max abs Δ m |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(
                f"| {r['variant']} | {r['N']} | {r['threads']} | failed: {r['error'][:80]} | | | | |"
            )
            continue
        compile_s = "" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
        graphs = f"{r['graphs']} ({r['graph_breaks']})" if "graphs" in r else ""
        lines.append(
            f"| {r['variant']} | {r['N']} | {r['threads']} | {compile_s} | {r['median_ms']:.2f} | "
            f"{r['ratio_to_eager']:.2f} | {graphs} | {r['max_abs_diff_m']:.1e}{'' if r['agrees'] else ' ✗'} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smoke test: N = 20, 1 thread, 3 repeats")
    parser.add_argument("--out", type=Path, default=None, help="JSON file to write the rows to")
    args = parser.parse_args()
    sizes, threads = ((20,), (1,)) if args.quick else ((50, 200), (1, 2))
    repeats, warmup = (3, 1) if args.quick else (args.repeats, args.warmup)
    rows = run(sizes, threads, warmup, repeats)
    info = {
        "torch": torch.__version__,
        "machine": platform.machine(),
        "processor": platform.processor(),
        "quick": args.quick,
        "repeats": repeats,
        "warmup": warmup,
    }
    print(
        f"torch {info['torch']}, one scene, P = {P}, k = {STEPS}, no grad, median of {repeats} after {warmup}"
    )
    print(table(rows))
    for r in rows:
        if "choices" in r:
            print(
                f"N = {r['N']}, {r['threads']} thread(s): the trust head's choices {dict(zip(CANDIDATES, r['choices']))}"
            )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({**info, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
