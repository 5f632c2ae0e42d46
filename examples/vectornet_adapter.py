"""Wrap a VectorNet trajectory predictor with a map-diffusion refiner and train both, jointly.

    python examples/vectornet_adapter.py          # about 50 s on two idle CPU cores

Wrapping the host (here :class:`~mapdiffusion.models.vectornet_predictor.VectorNetPredictor`,
called with flat map vectors ``[x_s, y_s, x_e, y_e, attributes..., polyline_id]``) takes::

    from mapdiffusion import DenoiserConfig, MapDiffusion
    from mapdiffusion.adapters.vectornet import PREDICTOR, VectorNetRefiner, diffusion_config
from mapdiffusion.bench.predict_data import history_inputs, map_vectors

    diffusion = MapDiffusion(diffusion_config(num_attributes=4, denoiser=DenoiserConfig(kind="unet1d")))
    model = VectorNetRefiner(predictor, diffusion, schema=PREDICTOR)  # predictor used as is
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)              # host + denoiser
    for inputs, future, future_mask, gt_map_vectors in loader:
        prediction = model(**inputs)                                   # the host's own call
        loss = trajectory_loss(prediction, future, future_mask).total  # the host's own loss
        loss = loss + w * model.diffusion_loss(**inputs, target_vectors=gt_map_vectors)
        opt.zero_grad(); loss.backward(); opt.step()

The data: agents' poses along real tracks of the benchmark's train and test scenes
(``../shared/data``, via :mod:`mapdiffusion.data`; synthetic roads with a car driving along a lane
when the folder is absent), the 60 m x 30 m ground-truth map patch around each pose, the agent's
2 s history and 3 s future at 5 Hz. An online mapper's errors are simulated on the map (severity
1). The host predicts 6 future modes of the agent from the online map's vectors, refined by the
adapter; the loss is the host's winner-takes-all loss plus the diffusion loss against the
ground-truth vectors. It prints the losses, the per-point error of the online and refined map
vectors, and the host's minADE/minFDE fed the refined, the raw online and the ground-truth map.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from _prediction_samples import FUT, NUM_POINTS, load_samples, parse_args  # examples/ is on sys.path

from mapdiffusion import DenoiserConfig, MapDiffusion
from mapdiffusion.adapters.vectornet import PREDICTOR, VectorNetRefiner, diffusion_config
from mapdiffusion.bench.predict_data import history_inputs, map_vectors
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
from mapdiffusion.models.vectornet_predictor import (
    VectorNetPredictor,
    VectorNetPredictorConfig,
    trajectory_loss,
)

NUM_CLASSES = 4  # ElementClass values


@dataclass
class Samples:
    """Agent-centred samples; maps in the patch frame (m), positions in the same frame."""

    gt: np.ndarray  # (S, N, P, 2)
    online: np.ndarray  # (S, N, P, 2)
    mask: np.ndarray  # (S, N) valid in both
    classes: np.ndarray  # (S, N)
    history: np.ndarray  # (S, HIST + 1, 2), last = now
    future: np.ndarray  # (S, FUT, 2)
    future_mask: np.ndarray  # (S, FUT)
    origin: np.ndarray  # (S, 2) the agent now
    heading: np.ndarray  # (S,) the agent's yaw now (rad)


def assemble(items: list[dict], seed: int) -> Samples:
    """Pad the patches, simulate the online map, stack everything."""
    n = max(len(it["points"]) for it in items)
    gt = np.zeros((len(items), n, NUM_POINTS, 2), np.float32)
    classes = np.zeros((len(items), n), np.int64)
    gt_mask = np.zeros((len(items), n), bool)
    for i, it in enumerate(items):
        k = len(it["points"])
        gt[i, :k], classes[i, :k], gt_mask[i, :k] = it["points"], it["classes"], True
    online, online_mask, _ = simulate_online_map(gt, gt_mask, OnlineErrorConfig(severity=1), rng=seed)
    stack = lambda key, dt=np.float32: np.stack([np.asarray(it[key]) for it in items]).astype(dt)  # noqa: E731
    return Samples(
        gt,
        online.astype(np.float32),
        gt_mask & online_mask,
        classes,
        stack("history"),
        stack("future"),
        stack("future_mask", bool),
        stack("origin"),
        stack("heading"),
    )


def host_inputs(s: Samples, idx: np.ndarray, which: str = "online") -> tuple[dict, torch.Tensor]:
    """The host's call for samples ``idx`` (map: ``"online"`` or ``"gt"``) and the GT map rows."""
    mask = torch.as_tensor(s.mask[idx])
    n = max(int(mask.sum(1).max()), 1)  # trim padding shared with other batches
    order = torch.argsort(mask.to(torch.int8), dim=1, descending=True, stable=True)[:, :n]

    def take(a: np.ndarray) -> torch.Tensor:  # samples idx, valid elements first, N trimmed
        index = order.view(*order.shape, *([1] * (a.ndim - 2))).expand(-1, -1, *a.shape[2:])
        return torch.gather(torch.as_tensor(a[idx]), 1, index)

    mask, classes = take(s.mask), take(s.classes)
    rows, index, batch = map_vectors(take(s.online if which == "online" else s.gt), mask, classes)
    gt_rows, _, _ = map_vectors(take(s.gt), mask, classes)
    inputs = dict(
        map_vectors=rows,
        map_polyline_index=index,
        map_polyline_batch=batch,
        **history_inputs(torch.as_tensor(s.history[idx])),
        origin=torch.as_tensor(s.origin[idx]),
        heading=torch.as_tensor(s.heading[idx]),
    )
    return inputs, gt_rows


def endpoint_error(rows: torch.Tensor, gt_rows: torch.Tensor) -> float:
    """Mean distance (m) between corresponding vector endpoints."""
    d = (rows[:, :4] - gt_rows[:, :4]).view(-1, 2, 2).norm(dim=-1)
    return float(d.mean())


def main() -> None:
    args = parse_args(__doc__.splitlines()[0], batch=16)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    start = time.perf_counter()

    train_items, test_items, source = load_samples(args.data, args.seed)
    train, test = assemble(train_items, args.seed), assemble(test_items, args.seed + 1)
    print(
        f"data: {source}\n  {len(train.mask)} train / {len(test.mask)} test samples, "
        f"{train.mask.sum(1).mean():.1f} map elements per patch ({time.perf_counter() - start:.0f} s)"
    )

    predictor = VectorNetPredictor(
        VectorNetPredictorConfig(
            map_vector_dim=4 + NUM_CLASSES + 1,
            agent_vector_dim=6,
            future_steps=FUT,
            num_modes=6,
            hidden_dim=64,
        )
    )
    diffusion = MapDiffusion(
        diffusion_config(NUM_CLASSES, denoiser=DenoiserConfig(kind="unet1d", hidden_dim=32, depth=1))
    )
    model = VectorNetRefiner(predictor, diffusion, schema=PREDICTOR)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=args.steps)
    rng = np.random.default_rng(args.seed)
    t_train = time.perf_counter()
    for step in range(1, args.steps + 1):
        idx = rng.choice(len(train.mask), args.batch, replace=False)
        inputs, gt_rows = host_inputs(train, idx)
        fut, fmask = torch.as_tensor(train.future[idx]), torch.as_tensor(train.future_mask[idx])
        host = trajectory_loss(model(**inputs), fut, fmask)
        diff = model.diffusion_loss(**inputs, target_vectors=gt_rows)
        loss = host.total + args.diffusion_weight * diff
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step == 1 or step % 50 == 0:
            print(
                f"step {step:4d}  host loss {float(host.total.detach()):6.3f} "
                f"(minADE {float(host.min_ade):5.2f} m)  diffusion loss {float(diff.detach()):.5f}"
                f"  ({time.perf_counter() - t_train:.0f} s)"
            )

    model.eval()
    idx = np.arange(len(test.mask))
    fut, fmask = torch.as_tensor(test.future), torch.as_tensor(test.future_mask)
    with torch.no_grad():
        inputs, gt_rows = host_inputs(test, idx)
        refined = model.refine_vectors(
            inputs["map_vectors"], inputs["map_polyline_index"], inputs["map_polyline_batch"]
        )
        predictions = {
            "refined map (adapter)": model(**inputs),
            "raw online map": predictor(**inputs),
            "ground-truth map": predictor(**host_inputs(test, idx, "gt")[0]),
        }
    results = {name: trajectory_loss(p, fut, fmask) for name, p in predictions.items()}
    moved = predictions["ground-truth map"].trajectories - predictions["raw online map"].trajectories
    before, after = endpoint_error(inputs["map_vectors"], gt_rows), endpoint_error(refined, gt_rows)
    print(f"\nheld-out: {len(idx)} samples, {gt_rows.shape[0]} map vectors")
    print(f"per-point error of the online map vectors : {before:.3f} m")
    print(
        f"per-point error of the refined map vectors: {after:.3f} m ({100 * (before - after) / before:+.1f} %)"
    )
    for name, r in results.items():
        print(f"host fed the {name:22s}: minADE {float(r.min_ade):.3f} m  minFDE {float(r.min_fde):.3f} m")
    print(
        f"how much the map matters to the host: predictions move {float(moved.norm(dim=-1).mean()):.3f} m "
        "on average between the online and the ground-truth map"
    )
    print(f"total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
