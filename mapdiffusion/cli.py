"""The ``mapdiffusion`` console script: benchmarks and demos, each loaded only when called."""

from __future__ import annotations

import argparse
import json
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


def _bench_plan(args) -> None:
    from mapdiffusion.bench import plan_bench

    plan_bench.main(args)


def _train_refiner(args) -> None:
    from mapdiffusion.training import FIELD_DOCS, load_train_config, train_refiner

    if args.print_config:
        from mapdiffusion.training import TrainConfig

        defaults = TrainConfig().to_dict()
        for key, doc in FIELD_DOCS.items():
            section, name = key.split(".")
            print(f"{key} = {json.dumps(defaults[section][name])}  # {doc}")
        return
    overrides = list(args.set or [])
    for flag, key in (
        ("data", "data.root"),
        ("online", "data.online"),
        ("ground_truth", "data.ground_truth"),
    ):
        if getattr(args, flag) is not None:
            overrides.append(f"{key}={json.dumps(getattr(args, flag))}")
    if args.steps is not None:
        overrides.append(f"schedule.steps={args.steps}")
    if args.out is None:
        raise SystemExit("train-refiner: --out is required")
    try:
        config = load_train_config(args.config, overrides)
    except ValueError as e:
        raise SystemExit(f"train-refiner: {e}") from None
    try:
        result = train_refiner(config, args.out, resume=args.resume, progress=not args.no_progress)
    except (ValueError, FileNotFoundError, FileExistsError) as e:  # bad data or a bad --out: no traceback
        raise SystemExit(f"train-refiner: {e}") from None
    if result.stopped_by is not None:
        raise SystemExit(128 + result.stopped_by)


def _refine(args) -> None:
    from mapdiffusion.refine_file import refine_result_file

    try:
        refine_result_file(
            args.checkpoint,
            args.input,
            args.out,
            layout=args.layout,
            batch_size=args.batch_size,
            num_steps=args.num_steps,
            spread=args.spread,
            progress=not args.no_progress,
        )
    except (ValueError, FileNotFoundError) as e:  # a bad file or argument: the message, no traceback
        raise SystemExit(f"refine: {e}") from None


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
    p.add_argument(
        "--out",
        required=True,
        help="output folder (results.json, refined.png, models/ with each trained refiner, patch cache)",
    )
    p.add_argument("--quick", action="store_true", help="a small budget (about 3 minutes)")
    p.add_argument(
        "--quality",
        action="store_true",
        help="one neighbour-layer refiner trained 6x longer, and its regression twin (over an hour on 2 cores)",
    )
    p.add_argument(
        "--womd",
        action="store_true",
        help="train on the WOMD training scenes too (20 patches each); the test split is unchanged",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="load each refiner OUT/models keeps from a run of the same settings and training data "
        "instead of training it again",
    )
    p.set_defaults(func=_bench_map)
    p = sub.add_parser(
        "bench-predict",
        help="trajectory prediction on real tracks: ground-truth vs online vs online + map diffusion",
    )
    p.add_argument(
        "--data", default=None, help="data root laid out like ../shared/data (required but with --merge)"
    )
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
    p.add_argument(
        "--variants",
        nargs="+",
        metavar="NAME",
        help="only these rows, by name: vectornet:online, qcnet:online+diffusion:pt2pl:unet1d, ...",
    )
    p.add_argument("--seeds", nargs="+", type=int, metavar="S", help="only these seeds (default 0 1 2)")
    p.add_argument("--horizons", nargs="+", type=float, metavar="H", help="only these horizons in s (3 6)")
    p.add_argument(
        "--cache", default=None, help="sample cache folder (default OUT/cache); runs can share one"
    )
    p.add_argument(
        "--merge",
        nargs="+",
        metavar="RUN",
        help="merge these run folders' results.json into OUT and print the tables (no training)",
    )
    p.set_defaults(func=_bench_predict)
    p = sub.add_parser(
        "bench-plan",
        help="planning on real maps: the fusion stack on ground-truth, online and refined maps, NAVSIM metrics",
    )
    p.add_argument("--data", required=True, help="data root laid out like ../shared/data")
    p.add_argument(
        "--test-data", default=None, help="another root of the same layout, scored as split 'extra'"
    )
    p.add_argument("--out", required=True, help="output folder (results.json, planning.png, sample cache)")
    p.add_argument("--quick", action="store_true", help="a small budget (at most 5 minutes)")
    p.add_argument(
        "--validate",
        action="store_true",
        help="score the WOMD validation scenes instead of the test split (for choosing settings)",
    )
    p.set_defaults(func=_bench_plan)
    p = sub.add_parser(
        "train-refiner",
        help="train a refiner on a data folder (simulated online maps) or on paired result files",
    )
    p.add_argument(
        "--config", default=None, help="JSON config (sections model, data, schedule); defaults when absent"
    )
    p.add_argument(
        "--data", default=None, help="(a) a data folder of any layout the readers know (data.root)"
    )
    p.add_argument(
        "--online", default=None, help="(b) an online MapTR / StreamMapNet result file (data.online)"
    )
    p.add_argument("--ground-truth", default=None, help="(b) its ground truth (data.ground_truth)")
    p.add_argument("--steps", type=int, default=None, help="schedule.steps")
    p.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE", help="override one config field")
    p.add_argument("--out", default=None, help="output folder: state.pt, metrics.jsonl, refiner.safetensors")
    p.add_argument("--resume", action="store_true", help="carry on from the state.pt in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--print-config", action="store_true", help="print every config field, its default and meaning"
    )
    p.set_defaults(func=_train_refiner)
    p = sub.add_parser("refine", help="refine a MapTR / StreamMapNet result file with a trained refiner")
    p.add_argument("--checkpoint", required=True, help="a refiner checkpoint (refiner.safetensors)")
    p.add_argument("--input", required=True, help="the result file to refine")
    p.add_argument("--out", required=True, help="where to write the refined file (same layout)")
    p.add_argument("--layout", choices=["maptr", "streammapnet"], default=None, help="detected when absent")
    p.add_argument("--batch-size", type=int, default=32, help="samples per refine call")
    p.add_argument("--num-steps", type=int, default=1, help="denoising steps from the deterministic start")
    p.add_argument("--spread", action="store_true", help="add each point's predicted error (m) as 'spread'")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_refine)
    return parser


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
