"""The ``mapdiffusion`` console script: benchmarks and demos, each loaded only when called."""

from __future__ import annotations

import argparse
import logging


def _latency(args) -> None:
    from mapdiffusion.bench import latency

    latency.main(args)


def _bench_map(args) -> None:
    from mapdiffusion.bench import map_bench

    map_bench.main(args)


def _bench_predict(args) -> None:
    from mapdiffusion.bench import predict_bench

    predict_bench.main(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mapdiffusion", description="Truncated map diffusion for online HD maps."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("bench-latency", help="refine() latency per scene next to one denoiser forward pass")
    p.add_argument("--repeats", type=int, default=10, help="timed runs per cell (median reported)")
    p.add_argument("--out", default=None, help="folder for latency.json")
    p.set_defaults(func=_latency)
    p = sub.add_parser(
        "bench-map", help="map denoising on real patches: learned refiners vs classical baselines"
    )
    p.add_argument("--data", required=True, help="data root laid out like ../shared/data")
    p.add_argument(
        "--test-data", default=None, help="another root of the same layout, scored as split 'extra'"
    )
    p.add_argument("--out", required=True, help="output folder (results.json, refined.png, patch cache)")
    p.add_argument("--quick", action="store_true", help="a small budget (about 3 minutes)")
    p.add_argument(
        "--quality",
        action="store_true",
        help="one neighbour-layer refiner trained 6x longer, and its regression twin (about 25 minutes)",
    )
    p.add_argument(
        "--womd",
        action="store_true",
        help="train on the WOMD training scenes too (20 patches each); the test split is unchanged",
    )
    p.set_defaults(func=_bench_map)
    p = sub.add_parser(
        "bench-predict",
        help="trajectory prediction on real tracks: ground-truth vs online vs online + map diffusion",
    )
    p.add_argument("--data", required=True, help="data root laid out like ../shared/data")
    p.add_argument(
        "--test-data", default=None, help="another root of the same layout, scored as split 'extra'"
    )
    p.add_argument("--out", required=True, help="output folder (results.json, prediction.png, sample cache)")
    p.add_argument("--quick", action="store_true", help="a small budget (at most 5 minutes)")
    p.add_argument(
        "--validate",
        action="store_true",
        help="score the WOMD validation scenes instead of the test split (for choosing settings)",
    )
    p.add_argument(
        "--reliance",
        action="store_true",
        help="only the map-reliance rows: each predictor fed no map, the ground truth, the online map",
    )
    p.set_defaults(func=_bench_predict)
    return parser


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
