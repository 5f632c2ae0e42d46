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

import time

import numpy as np
import torch
from _prediction_samples import FUT, HIST, NUM_POINTS, load_samples, parse_args  # examples/ is on sys.path
from einops import rearrange
from torch import nn

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, cartesian
from mapdiffusion.adapters.cartesian import PolylineRefiner
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
from mapdiffusion.models.vectornet_predictor import TrajectoryPrediction, trajectory_loss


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
    args = parse_args(__doc__.splitlines()[0], batch=8)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    start = time.perf_counter()

    train_items, test_items, source = load_samples(args.data, args.seed)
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
