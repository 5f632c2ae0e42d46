"""Hook map diffusion into a QCNet map encoder and train it jointly with the host's loss.

Runs in about a minute on two CPU cores:

    python examples/qcnet_adapter.py            # real patches from ../shared/data when present
    python examples/qcnet_adapter.py --synthetic --layout maptr

Ground-truth patches (60 m x 30 m, ego frame) come from the Argoverse 2 logs of the shared data
folder, read by :mod:`mapdiffusion.data` (one log is held out for evaluation), or from
:mod:`mapdiffusion.synthetic` when the folder or the data package is missing. A simulated online
mapper (:func:`~mapdiffusion.evaluation.online_errors.simulate_online_map`, severity 1, with
dropouts and false positives) predicts each patch; its output is written as a MapTR or StreamMapNet
prediction dict (:func:`~mapdiffusion.data.layouts.to_layout`: host label ids, no centerlines, in
shuffled order), exactly what such a mapper hands over. The bridge
:func:`~mapdiffusion.adapters.qcnet_online.online_map_fields` builds QCNet's map fields from it and
matches it to the patch's ground truth (in the same layout): Hungarian matching on Chamfer distance
within each class, the matched ground truth resampled and oriented like each online element and
stored under the adapter's ``gt_`` keys; false positives stay in the map with ``gt_valid`` False
(and their own geometry as the diffusion target); missed elements are counted. The reference
:class:`~mapdiffusion.models.QCNetMapEncoder` is wrapped with the ``cart``, ``pt2pl`` and ``pl2pl``
stages and trained with a stand-in host loss (a head on ``x_pl`` regresses each matched polygon's
ground-truth shape) plus the diffusion loss. It prints the matching, the losses, then, on held-out
patches, how far each stage's refined rows moved toward the ground-truth rows compared with the
online rows, over the rows that have a ground truth.

From a mapper's output to the fields, per sample (collate with ``Batch.from_data_list``)::

    from mapdiffusion.adapters.qcnet_online import online_map_fields

    fields = online_map_fields(prediction, "streammapnet", ground_truth)  # dicts: vectors, labels, scores
    data, report = fields.data, fields.report      # report: matched, false positives, missed

Wrapping a host takes about ten lines::

    from mapdiffusion.adapters.qcnet import default_diffusion, wrap_map_encoder

    encoder = model.encoder.map_encoder            # the host's QCNetMapEncoder instance
    stages = ("pt2pl", "pl2pl")
    handle = wrap_map_encoder(
        encoder, {s: default_diffusion(s, encoder.input_dim) for s in stages}, stages=stages
    )
    optimizer = torch.optim.AdamW([*model.parameters(), *handle.parameters()], lr=5e-4)
    # a training step; data carries the GT map under map_point/map_polygon gt_position, gt_orientation
    loss = host_loss(model(data), data) + handle.diffusion_loss(data)
    loss.backward(); optimizer.step(); optimizer.zero_grad()
    handle.remove()                                # the encoder is unwrapped again
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch_geometric.data import Batch

from mapdiffusion.adapters.qcnet import default_diffusion, wrap_map_encoder
from mapdiffusion.adapters.qcnet_online import online_map_fields
from mapdiffusion.adapters.qcnet_relations import pl2pl_edges
from mapdiffusion.data.layouts import Layout, to_layout
from mapdiffusion.data.schema import ElementClass
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
from mapdiffusion.models import QCNetMapEncoder
from mapdiffusion.synthetic import synthetic_batch

STAGES = ("cart", "pt2pl", "pl2pl")
CHANNELS = {
    "cart": ("x (m)", "y (m)", "orientation (rad)"),
    "pt2pl": ("distance (m)", "angle (rad)", "Δheading (rad)"),
    "pl2pl": ("distance (m)", "angle (rad)", "Δheading (rad)"),
}
ANGLES = {"cart": (2,), "pt2pl": (1, 2), "pl2pl": (1, 2)}
NUM_POINTS = 10
RADIUS = 30.0  # m, pl2pl proximity radius inside the 60 m x 30 m crop
MAPPER = OnlineErrorConfig(false_positive_rate=0.5)  # default errors, dropouts, ~0.5 ghosts a patch
MAX_MATCH = 2.0  # m, Chamfer distance beyond which an online element is a false positive


def real_patches(root: Path) -> tuple[list, list, str]:
    """Ground-truth patches of the Argoverse 2 logs: all but the last for training."""
    from mapdiffusion.data import PatchConfig, PoseSampler, discover_scenes, sample_patches

    refs = [r for r in discover_scenes(root) if r.name.startswith("av2")]
    if len(refs) < 2:
        raise FileNotFoundError(f"fewer than two Argoverse 2 scenes under {root}")
    config = PatchConfig(num_points=NUM_POINTS)
    split = []
    for part in (refs[:-1], refs[-1:]):
        patches = []
        for ref in part:
            patches += sample_patches(ref.load(), config, PoseSampler(stride=5, max_poses=40))
        split.append([(p.points, p.classes) for p in patches if len(p) > 0])
    names = ", ".join(r.name for r in refs[:-1])
    return split[0], split[1], f"Argoverse 2 ({names}; held out: {refs[-1].name})"


def synthetic_patches() -> tuple[list, list, str]:
    def cut(num, seed):
        batch = synthetic_batch(num, num_points=NUM_POINTS, seed=seed)
        return [(p[m], c[m]) for p, m, c in zip(batch.points, batch.element_mask, batch.classes)]

    return cut(80, 0), cut(24, 1), "synthetic roads (mapdiffusion.synthetic)"


def mapper_output(points, classes, layout: Layout, rng) -> dict:
    """A simulated online mapper's prediction dict for one patch, in ``layout``'s ids."""
    online, mask, info = simulate_online_map(points, None, MAPPER, rng=rng)
    source = info.source_index  # ground-truth element of every slot (ghosts: the copied one)
    slot_classes = np.where(source >= 0, classes[np.maximum(source, 0)], int(ElementClass.DIVIDER))
    pred = to_layout(online, slot_classes, layout, mask=mask, centerlines="drop")
    order = rng.permutation(len(pred.labels))  # a mapper's queries come in no particular order
    return {"vectors": pred.vectors[order], "labels": pred.labels[order]}


def graphs(patches: list, draws: int, seed: int, layout: Layout) -> tuple[list, dict]:
    """One HeteroData per (patch, simulated online map) through the bridge, and the match counts."""
    out = []
    counts = {"matched": 0, "false_positives": 0, "missed": 0, "centerlines left out": 0}
    per_class: dict[str, list[int]] = {}
    rng = np.random.default_rng(seed)
    for points, classes in patches:
        gt = to_layout(points, classes, layout, centerlines="drop")
        counts["centerlines left out"] += draws * gt.num_dropped_centerlines
        for _ in range(draws):
            fields = online_map_fields(
                mapper_output(points, classes, layout, rng), layout, gt.as_dict(), max_distance=MAX_MATCH
            )
            report = fields.report
            counts["matched"] += report.num_matched
            counts["false_positives"] += report.num_false_positives
            counts["missed"] += report.num_missed
            for name, c in report.per_class().items():
                row = per_class.setdefault(name, [0, 0, 0])
                row[0] += c["matched"]
                row[1] += c["false_positives"]
                row[2] += c["missed"]
            if fields.data["map_polygon"].num_nodes:
                out.append(fields.data)
    return out, {**counts, "per_class": per_class}


def print_matching(name: str, counts: dict) -> None:
    print(
        f"  {name}: {counts['matched']} online elements matched, {counts['false_positives']} false "
        f"positives (kept, gt_valid False), {counts['missed']} ground-truth elements missed, "
        f"{counts['centerlines left out']} ground-truth centerlines left out (no layout id)"
    )
    for cls, (m, fp, miss) in sorted(counts["per_class"].items()):
        print(f"    {cls:13s} matched {m:5d}   false positives {fp:4d}   missed {miss:4d}")


def gt_shape(data) -> torch.Tensor:
    """Host target: each polygon's ground-truth shape, ``[chord (m) / 10, turning (rad)]``.

    Chord: distance from its first to its last point; turning: heading change between them.
    Intrinsic to the ground-truth map (no frame), and blurred by the online errors.
    """
    src, dst = data["map_point", "to", "map_polygon"].edge_index
    n = data["map_polygon"].num_nodes
    first = torch.full((n,), src.numel(), dtype=torch.long).scatter_reduce(0, dst, src, "amin")
    last = torch.zeros(n, dtype=torch.long).scatter_reduce(0, dst, src, "amax")
    pt = data["map_point"]
    chord = (pt.gt_position[last, :2] - pt.gt_position[first, :2]).norm(dim=-1)
    turn = pt.gt_orientation[last] - pt.gt_orientation[first]
    turn = torch.remainder(turn + math.pi, 2 * math.pi) - math.pi
    return torch.stack([chord / 10, turn], dim=-1)


def host_loss(encoder, head, data) -> torch.Tensor:
    """Over the polygons with a ground truth (false positives have none)."""
    valid = data["map_polygon"].gt_valid
    error = (head(encoder(data)["x_pl"][:, -1]) - gt_shape(data)).square().mean(-1)
    return (error * valid).sum() / valid.sum().clamp(min=1)


def build(seed: int):
    torch.manual_seed(seed)
    encoder = QCNetMapEncoder(
        "argoverse_v2",
        input_dim=2,
        hidden_dim=32,
        num_historical_steps=1,
        pl2pl_radius=RADIUS,
        num_freq_bands=8,
        num_layers=1,
        num_heads=2,
        head_dim=16,
        dropout=0.0,
    )
    return encoder, nn.Linear(32, 2)


def train(train_set, steps, batch_size, seed, stages, host_gradient=1.0):
    encoder, head = build(seed)
    models = {s: default_diffusion(s, encoder=encoder) for s in stages}  # the defaults, scaled by the host
    handle = wrap_map_encoder(encoder, models, stages=stages, host_gradient=host_gradient)
    params = [*encoder.parameters(), *head.parameters(), *handle.parameters()]
    optimizer = torch.optim.AdamW(params, lr=2e-3)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    history = []
    for step in range(1, steps + 1):
        data = Batch.from_data_list([train_set[i] for i in rng.choice(len(train_set), batch_size)])
        host = host_loss(encoder, head, data)
        diff = handle.diffusion_loss(data, gen) if stages else host.new_zeros(())
        (host + diff).backward()
        optimizer.step()
        optimizer.zero_grad()
        history.append((host.item(), diff.item()))
        if step % max(1, steps // 6) == 0 or step == 1:
            h, d = np.mean(history[-25:], axis=0)
            print(f"  step {step:4d}   host loss {h:.4f}   diffusion loss {d:.4f}")
    return encoder, head, handle


def wrapped_error(x: torch.Tensor, angles: tuple[int, ...]) -> torch.Tensor:
    x = x.clone()
    for c in angles:
        x[:, c] = torch.remainder(x[:, c] + math.pi, 2 * math.pi) - math.pi
    return x.abs()


def rows_with_ground_truth(handle, test: Batch, stage: str) -> torch.Tensor:
    """Which of a stage's rows have a ground truth: pt2pl and cart rows are the pt2pl edges (one per
    point), pl2pl rows QCNet's merged polygon edges; a row with a false positive has none."""
    if stage == "pl2pl":
        pos = test["map_polygon"].position
        edges = pl2pl_edges(test, pos, RADIUS, handle.encoder.pl2pl_max_num_neighbors)
        valid = test["map_polygon"].gt_valid
        return valid[edges[0]] & valid[edges[1]]
    return test["map_point"].gt_valid[test["map_point", "to", "map_polygon"].edge_index[0]]


@torch.no_grad()
def evaluate(handle, test: Batch) -> None:
    print(
        f"\n{'stage':6s} {'channel':18s} {'online→GT':>10s} {'refined→GT':>11s} {'change':>8s} {'rows closer':>12s}"
    )
    for stage in handle.stages:
        rows = handle.stage_rows(test, stage)
        keep = rows_with_ground_truth(handle, test, stage)
        e_on = wrapped_error(rows.online - rows.target, ANGLES[stage])[keep]
        e_re = wrapped_error(rows.refined - rows.target, ANGLES[stage])[keep]
        for c, name in enumerate(CHANNELS[stage]):
            on, re = float(e_on[:, c].mean()), float(e_re[:, c].mean())
            closer = float((e_re[:, c] < e_on[:, c]).float().mean())
            print(
                f"{stage:6s} {name:18s} {on:10.4f} {re:11.4f} {100 * (re - on) / max(on, 1e-12):+7.1f}% {100 * closer:11.1f}%"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="optimiser steps")
    parser.add_argument("--batch-size", type=int, default=4, help="scenes per step")
    parser.add_argument("--synthetic", action="store_true", help="skip the real data")
    parser.add_argument(
        "--layout", choices=[x.value for x in Layout], default="streammapnet", help="the mapper's layout"
    )
    parser.add_argument(
        "--host-gradient",
        type=float,
        default=0.0,
        help="share of the host loss's gradient that trains the refiners (1 = fully joint)",
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)  # tiny tensors: one thread beats two fighting over shared cores
    start = time.time()
    root = Path(os.environ.get("MAPDIFFUSION_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    try:
        if args.synthetic:
            raise FileNotFoundError("--synthetic")
        train_patches, test_patches, source = real_patches(root)
    except (ImportError, OSError, ValueError, KeyError) as err:
        print(f"real data unavailable ({err}); using synthetic roads")
        train_patches, test_patches, source = synthetic_patches()
    layout = Layout(args.layout)
    train_set, train_counts = graphs(train_patches, draws=3, seed=args.seed, layout=layout)
    test_set, test_counts = graphs(test_patches, draws=1, seed=args.seed + 1, layout=layout)
    test = Batch.from_data_list(test_set)
    print(
        f"maps: {source}\nonline maps: simulated {layout.value} predictions, matched within {MAX_MATCH} m\n"
        f"  {len(train_set)} training graphs, {len(test_set)} held-out graphs "
        f"({test['map_polygon'].num_nodes} polygons, {test['map_point'].num_nodes} points)"
    )
    print_matching("training", train_counts)
    print_matching("held out", test_counts)

    print(f"\nhost alone ({args.steps} steps, no adapter)")
    base_encoder, base_head, _ = train(train_set, args.steps, args.batch_size, args.seed, ())
    print(
        f"\nhost + map diffusion, stages {'+'.join(STAGES)}, host_gradient {args.host_gradient}"
        f" ({args.steps} steps)"
    )
    encoder, head, handle = train(
        train_set, args.steps, args.batch_size, args.seed, STAGES, args.host_gradient
    )

    gen = torch.Generator().manual_seed(123)
    with torch.no_grad():
        base = float(host_loss(base_encoder, base_head, test))
        ours = float(host_loss(encoder, head, test))
        diff = float(handle.diffusion_loss(test, gen))
    print(
        f"\nheld-out host loss: host alone {base:.4f}   host + map diffusion {ours:.4f}"
        f"   (diffusion loss {diff:.4f})"
    )
    evaluate(handle, test)
    handle.remove()
    print(f"\ntotal time {time.time() - start:.0f} s\n\nFrom a mapper's output to a wrapped host:\n")
    print(__doc__[__doc__.index("    from mapdiffusion.adapters") :].rstrip())


if __name__ == "__main__":
    main()
