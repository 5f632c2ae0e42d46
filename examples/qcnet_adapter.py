"""Hook map diffusion into a QCNet map encoder and train it jointly with the host's loss.

Runs in about a minute on two CPU cores:

    python examples/qcnet_adapter.py            # real patches from ../shared/data when present
    python examples/qcnet_adapter.py --synthetic

Ground-truth patches (60 m x 30 m, ego frame) come from the Argoverse 2 logs of the shared data
folder, read by :mod:`mapdiffusion.data` (one log is held out for evaluation), or from
:mod:`mapdiffusion.synthetic` when the folder or the data package is missing. Each patch's online
map is simulated by :func:`~mapdiffusion.evaluation.online_errors.simulate_online_map` (severity
1); both become QCNet ``HeteroData`` graphs (:func:`~mapdiffusion.models.map_to_heterodata`) and the
ground truth is stored beside the online map under the adapter's ``gt_`` keys. The reference
:class:`~mapdiffusion.models.QCNetMapEncoder` is wrapped with the ``cart``, ``pt2pl`` and ``pl2pl``
stages and trained with a stand-in host loss (a head on ``x_pl`` regresses each online polygon's
pose error in its own frame, a self-supervised target from the ground truth) plus the diffusion
loss. It prints the losses, then, on held-out patches, how far each stage's refined rows moved
toward the ground-truth rows compared with the online rows.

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

from mapdiffusion.adapters.qcnet import default_diffusion, with_ground_truth, wrap_map_encoder
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
from mapdiffusion.models import QCNetMapEncoder, map_to_heterodata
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


def graphs(patches: list, draws: int, seed: int) -> list:
    """One HeteroData per (patch, simulated online map), the ground truth under the gt_ keys."""
    out = []
    rng = np.random.default_rng(seed)
    for points, classes in patches:
        for _ in range(draws):
            online, mask, _ = simulate_online_map(points, None, OnlineErrorConfig(), rng=rng)
            keep = mask[: len(points)]
            if keep.sum() == 0:
                continue
            cls = [int(c) for c in classes[keep]]
            data = map_to_heterodata(list(online[: len(points)][keep]), cls)
            out.append(with_ground_truth(data, map_to_heterodata(list(points[keep]), cls)))
    return out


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
    return (head(encoder(data)["x_pl"][:, -1]) - gt_shape(data)).square().mean()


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
    small = dict(hidden_dim=32, depth=1, num_heads=4)
    models = {
        s: default_diffusion(s, 2, **small, **({"distance_scale": RADIUS / 2} if s == "pl2pl" else {}))
        for s in stages
    }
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


@torch.no_grad()
def evaluate(handle, test: Batch) -> None:
    print(
        f"\n{'stage':6s} {'channel':18s} {'online→GT':>10s} {'refined→GT':>11s} {'change':>8s} {'rows closer':>12s}"
    )
    for stage in handle.stages:
        rows = handle.stage_rows(test, stage)
        e_on = wrapped_error(rows.online - rows.target, ANGLES[stage])
        e_re = wrapped_error(rows.refined - rows.target, ANGLES[stage])
        for c, name in enumerate(CHANNELS[stage]):
            on, re = float(e_on[:, c].mean()), float(e_re[:, c].mean())
            closer = float((e_re[:, c] < e_on[:, c]).float().mean())
            print(
                f"{stage:6s} {name:18s} {on:10.4f} {re:11.4f} {100 * (re - on) / max(on, 1e-12):+7.1f}% {100 * closer:11.1f}%"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150, help="optimiser steps")
    parser.add_argument("--batch-size", type=int, default=4, help="scenes per step")
    parser.add_argument("--synthetic", action="store_true", help="skip the real data")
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
    train_set = graphs(train_patches, draws=3, seed=args.seed)
    test_set = graphs(test_patches, draws=1, seed=args.seed + 1)
    test = Batch.from_data_list(test_set)
    print(
        f"maps: {source}\n  {len(train_set)} training graphs, {len(test_set)} held-out graphs "
        f"({test['map_polygon'].num_nodes} polygons, {test['map_point'].num_nodes} points)"
    )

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
    print(f"\ntotal time {time.time() - start:.0f} s\n\nWrapping a host:\n")
    print(__doc__[__doc__.index("    from mapdiffusion.adapters") :].rstrip())


if __name__ == "__main__":
    main()
