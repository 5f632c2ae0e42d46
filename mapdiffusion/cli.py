"""The ``mapdiffusion`` console script: benchmarks and demos, each loaded only when called."""

from __future__ import annotations

import argparse
import logging


def _latency(args) -> None:
    from mapdiffusion.bench import latency

    latency.main(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mapdiffusion", description="Truncated map diffusion for online HD maps."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("bench-latency", help="refine() latency per scene next to one denoiser forward pass")
    p.add_argument("--repeats", type=int, default=10, help="timed runs per cell (median reported)")
    p.add_argument("--out", default=None, help="folder for latency.json")
    p.set_defaults(func=_latency)
    return parser


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
