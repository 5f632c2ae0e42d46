"""Refine online-map polylines ``(B, N, P, 2)`` in front of a polyline-encoding predictor, jointly trained.

    python examples/cartesian_polylines.py        # about 75 s on two idle CPU cores

Any host whose encoder takes Cartesian polylines (MapTR / StreamMapNet outputs feeding a HiVT- or
DenseTNT-style predictor) is wrapped with :class:`~mapdiffusion.adapters.cartesian.PolylineRefiner`;
here the host also receives the refiner's per-point spread as a third channel::

    from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, cartesian
    from mapdiffusion.adapters.cartesian import PolylineRefiner

    diffusion = MapDiffusion(MapDiffusionConfig(codec=cartesian((30.0, 15.0)), denoiser=DenoiserConfig(kind="unet1d")))
    model = PolylineRefiner(host, diffusion, pass_spread=True, num_samples=4, spread_as="channel")
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)               # host + denoiser
    for online, gt, mask, history, future, future_mask in loader:
        prediction = model(online, mask, None, history)                 # host(polylines+spread, mask, None, history)
        loss = trajectory_loss(prediction, future, future_mask).total   # the host's own loss
        loss = loss + w * model.diffusion_loss(online, gt, mask)
        opt.zero_grad(); loss.backward(); opt.step()

The data: agents' poses along real tracks of the benchmark's train and test scenes
(``../shared/data``, via :mod:`mapdiffusion.data`; synthetic roads with a car driving along a lane
when the folder is absent), the ground-truth 60 m x 30 m patch around each pose, the agent's 2 s
history and 3 s future at 5 Hz; an online mapper's errors are simulated on the map (severity 1).
It prints the losses, the per-point error of the online and the refined polylines, the spread
where the online map is worst and best, and the host's minADE/minFDE.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch
from einops import rearrange
from torch import nn

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, cartesian
from mapdiffusion.adapters.cartesian import PolylineRefiner
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
from mapdiffusion.models.vectornet_predictor import TrajectoryPrediction, trajectory_loss

HIST, FUT, STEP, DT = 10, 15, 2, 0.2  # 2 s history, 3 s future, every 2nd 10 Hz step (s)
NUM_POINTS = 11
DATA = Path(os.environ.get("MAPDIFFUSION_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


class PolylinePredictor(nn.Module):
    """The host: encodes polylines ``(B, N, P, C)`` and a history ``(B, H + 1, 2)``, predicts K modes.

    Per-point MLP and max-pool along each polyline (PointNet / VectorNet subgraph), the agent's
    history as a query attending to the elements, an MLP head for K trajectories (m, relative to
    the agent's current position) and their logits.
    """

    def __init__(self, in_dim: int = 3, hidden: int = 64, modes: int = 6) -> None:
        super().__init__()
        self.modes = modes
        self.point = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, hidden)
        )
        self.agent = nn.Sequential(
            nn.Linear(2 * (HIST + 1), hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, hidden)
        )
        self.attention = nn.MultiheadAttention(hidden, 4, batch_first=True)
        self.head = nn.Sequential(
            nn.Linear(2 * hidden, hidden), nn.ReLU(), nn.Linear(hidden, modes * (2 * FUT + 1))
        )

    def forward(self, polylines, element_mask, point_mask, history):
        now = history[:, -1:]
        x = polylines.clone()
        x[..., :2] = x[..., :2] - now[:, None]  # centre on the agent
        valid = element_mask[..., None] if point_mask is None else point_mask & element_mask[..., None]
        h = self.point(x / 10.0).masked_fill(~valid[..., None], -1e4).amax(2)  # (B, N, H)
        q = self.agent(rearrange((history - now) / 10.0, "b t c -> b (t c)"))[:, None]
        h = torch.cat([torch.zeros_like(q), h], 1)  # an always-valid "no map" token: N = 0 works
        keys = torch.cat([element_mask.new_ones(element_mask.shape[0], 1), element_mask], 1)
        att, _ = self.attention(q, h, h, key_padding_mask=~keys)
        out = self.head(torch.cat([q, att], -1)[:, 0])
        k = self.modes
        traj = rearrange(out[:, : k * FUT * 2], "b (k t c) -> b k t c", k=k, c=2) * 10.0 + now[:, None]
        return TrajectoryPrediction(traj, out[:, k * FUT * 2 :])


def real_samples(root: Path, split: str, poses_per_scene: int, seed: int) -> list[dict]:
    """Poses on moving tracks with a full history; their patches, histories and futures (agent frame)."""
    from mapdiffusion.data import PatchConfig, PoseSampler, discover_scenes, patches_at, split_scenes
    from mapdiffusion.geometry import to_local

    rng = np.random.default_rng(seed)
    out = []
    for ref in split_scenes(discover_scenes(root), split, strict=False):
        scene = ref.load()
        tracks = scene.tracks
        poses = [
            p
            for p in PoseSampler(stride=5, min_speed=2.0, seed=seed).poses(tracks)
            if p.time_index >= HIST * STEP
            and tracks.valid[p.track_index, p.time_index - HIST * STEP : p.time_index + 1 : STEP].all()
        ]
        if len(poses) > poses_per_scene:
            poses = [poses[i] for i in np.sort(rng.choice(len(poses), poses_per_scene, replace=False))]
        for pose, patch in zip(poses, patches_at(scene, poses, PatchConfig(num_points=NUM_POINTS))):
            a, t = pose.track_index, pose.time_index
            fut_t = t + STEP * np.arange(1, FUT + 1)
            fut_mask = (fut_t < tracks.num_steps) & tracks.valid[a, np.minimum(fut_t, tracks.num_steps - 1)]
            if fut_mask.sum() < 5 or len(patch) == 0:
                continue
            hist_t = t + STEP * np.arange(-HIST, 1)
            fut_t = np.minimum(fut_t, tracks.num_steps - 1)
            out.append(
                dict(
                    points=patch.points,
                    history=to_local(tracks.position[a, hist_t], pose.origin, pose.heading),
                    future=to_local(tracks.position[a, fut_t], pose.origin, pose.heading),
                    future_mask=fut_mask,
                )
            )
    return out


def synthetic_samples(num: int, seed: int) -> list[dict]:
    """Synthetic roads; the agent drives along a random lane centerline at 4-12 m/s."""
    from mapdiffusion.synthetic import CENTERLINE, synthetic_batch

    batch = synthetic_batch(num, NUM_POINTS, seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(num):
        lanes = np.flatnonzero(batch.element_mask[i] & (batch.classes[i] == CENTERLINE))
        if lanes.size == 0:
            continue
        lane = batch.points[i, rng.choice(lanes)].astype(np.float64)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=-1))])
        s_now, speed = rng.uniform(0.3, 0.6) * arc[-1], rng.uniform(4.0, 12.0)

        def at(s, arc=arc, lane=lane):
            return np.stack([np.interp(s, arc, lane[:, 0]), np.interp(s, arc, lane[:, 1])], -1)

        s_fut = s_now + speed * DT * np.arange(1, FUT + 1)
        out.append(
            dict(
                points=batch.points[i, : int(batch.element_mask[i].sum())],
                history=at(np.maximum(s_now + speed * DT * np.arange(-HIST, 1), 0.0)),
                future=at(s_fut),
                future_mask=s_fut <= arc[-1],
            )
        )
    return out


def assemble(items: list[dict], seed: int) -> dict[str, torch.Tensor]:
    """Pad the patches, simulate the online map, stack everything as tensors."""
    n = max(len(it["points"]) for it in items)
    gt = np.zeros((len(items), n, NUM_POINTS, 2), np.float32)
    gt_mask = np.zeros((len(items), n), bool)
    for i, it in enumerate(items):
        gt[i, : len(it["points"])], gt_mask[i, : len(it["points"])] = it["points"], True
    online, online_mask, _ = simulate_online_map(gt, gt_mask, OnlineErrorConfig(severity=1), rng=seed)
    stack = lambda key: torch.as_tensor(np.stack([np.asarray(it[key]) for it in items]))  # noqa: E731
    return dict(
        gt=torch.as_tensor(gt),
        online=torch.as_tensor(online, dtype=torch.float32),
        mask=torch.as_tensor(gt_mask & online_mask),
        history=stack("history").float(),
        future=stack("future").float(),
        future_mask=stack("future_mask").bool(),
    )


def take(data: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    """Samples ``idx``, with the element axis trimmed to the batch's largest valid count."""
    out = {k: v[idx] for k, v in data.items()}
    order = torch.argsort(out["mask"].to(torch.int8), dim=1, descending=True, stable=True)
    order = order[:, : max(int(out["mask"].sum(1).max()), 1)]
    for key in ("gt", "online"):
        out[key] = torch.gather(out[key], 1, order[..., None, None].expand(-1, -1, NUM_POINTS, 2))
    out["mask"] = torch.gather(out["mask"], 1, order)
    return out


def point_error(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-element mean point distance (m) of valid elements."""
    return (pred - gt).norm(dim=-1).mean(-1)[mask]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument(
        "--diffusion-weight",
        type=float,
        default=100.0,
        help="weight of the diffusion loss (latent units are small) against the host loss",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--data", type=Path, default=DATA, help="data root ($MAPDIFFUSION_DATA or ../shared/data)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads; these tensors are small, and one thread does not fight over shared cores",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    start = time.perf_counter()

    try:
        train_items, test_items = (
            real_samples(args.data, "train", 80, args.seed),
            real_samples(args.data, "test", 40, args.seed + 1),
        )
        if not train_items or not test_items:
            raise FileNotFoundError(f"no usable scenes under {args.data}")
        source = f"real tracks and maps from {args.data}"
    except (FileNotFoundError, ImportError, ValueError) as error:
        train_items, test_items = synthetic_samples(512, args.seed), synthetic_samples(128, args.seed + 1)
        source = f"synthetic roads ({error})"
    train, test = assemble(train_items, args.seed), assemble(test_items, args.seed + 1)
    print(
        f"data: {source}\n  {len(train['mask'])} train / {len(test['mask'])} test samples, "
        f"{float(train['mask'].sum(1).float().mean()):.1f} map elements per patch "
        f"({time.perf_counter() - start:.0f} s)"
    )

    host = PolylinePredictor(in_dim=3)
    diffusion = MapDiffusion(
        MapDiffusionConfig(
            codec=cartesian((30.0, 15.0)), denoiser=DenoiserConfig(kind="unet1d", hidden_dim=32, depth=1)
        )
    )
    model = PolylineRefiner(host, diffusion, pass_spread=True, num_samples=4, spread_as="channel")
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=args.steps)
    t_train = time.perf_counter()
    for step in range(1, args.steps + 1):
        b = take(train, torch.randint(0, len(train["mask"]), (args.batch,)))
        host_loss = trajectory_loss(
            model(b["online"], b["mask"], None, b["history"]), b["future"], b["future_mask"]
        )
        diff = model.diffusion_loss(b["online"], b["gt"], b["mask"])
        loss = host_loss.total + args.diffusion_weight * diff
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step == 1 or step % 50 == 0:
            print(
                f"step {step:4d}  host loss {float(host_loss.total.detach()):6.3f} "
                f"(minADE {float(host_loss.min_ade):5.2f} m)  diffusion loss {float(diff.detach()):.5f}"
                f"  ({time.perf_counter() - t_train:.0f} s)"
            )

    model.eval()
    b = take(test, torch.arange(len(test["mask"])))
    with torch.no_grad():
        out = model.refine(b["online"], b["mask"], generator=torch.Generator().manual_seed(0))
        pred = model(b["online"], b["mask"], None, b["history"])
        wrapped = trajectory_loss(pred, b["future"], b["future_mask"])
        with_gt = torch.cat([b["gt"], torch.zeros_like(b["gt"][..., :1])], -1)
        pred_gt = host(with_gt, b["mask"], None, b["history"])
        on_gt = trajectory_loss(pred_gt, b["future"], b["future_mask"])
        moved = (pred_gt.trajectories - pred.trajectories).norm(dim=-1).mean()
    before = point_error(b["online"], b["gt"], b["mask"])
    after = point_error(out.polylines, b["gt"], b["mask"])
    spread = out.spread.mean(-1)[b["mask"]]
    worst = before >= before.quantile(0.9)
    best = before <= before.quantile(0.1)
    print(f"\nheld-out: {len(b['mask'])} samples, {int(b['mask'].sum())} elements")
    print(f"per-point error of the online polylines : {float(before.mean()):.3f} m")
    print(
        f"per-point error of the refined polylines: {float(after.mean()):.3f} m "
        f"({100 * float((before.mean() - after.mean()) / before.mean()):+.1f} %)"
    )
    print(
        f"mean spread (K=4) on the 10 % worst / best online elements: "
        f"{float(spread[worst].mean()):.3f} / {float(spread[best].mean()):.3f} m"
    )
    print(
        f"host fed the refined map + spread : minADE {float(wrapped.min_ade):.3f} m  minFDE {float(wrapped.min_fde):.3f} m"
    )
    print(
        f"host fed the ground-truth map     : minADE {float(on_gt.min_ade):.3f} m  minFDE {float(on_gt.min_fde):.3f} m"
    )
    print(
        f"how much the map matters to the host: predictions move {float(moved):.3f} m on average "
        "between the refined online map and the ground-truth map"
    )
    print(f"total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
