"""The truncated-diffusion planner and its regression twin."""

from __future__ import annotations

import pytest
import torch

from mapdiffusion.fusion.planner import PlannerConfig, TruncatedDiffusionPlanner, kmeans_anchors
from mapdiffusion.fusion.raster import RasterConfig

GRID = RasterConfig(resolution=2.0)  # 25 x 25


def _futures(n=90, seed=0):
    gen = torch.Generator().manual_seed(seed)
    t = torch.arange(1, 9.0)
    # three manoeuvres: straight, left, right, with noise
    turn = torch.tensor([0.0, 0.3, -0.3]).repeat_interleave(n // 3)
    x = 3.0 * t
    y = turn[:, None] * t**2
    return torch.stack([x.expand(n, -1), y], -1) + 0.1 * torch.randn(n, 8, 2, generator=gen)


def _planner(diffusion=True, **kw):
    torch.manual_seed(0)
    cfg = PlannerConfig(bev_channels=4, agent_dim=8, num_anchors=6, hidden_dim=32, diffusion=diffusion, **kw)
    return TruncatedDiffusionPlanner(cfg, GRID, kmeans_anchors(_futures(), 6))


def _inputs(b=3, seed=0):
    gen = torch.Generator().manual_seed(seed)
    mask = torch.ones(b, 5, dtype=torch.bool)
    mask[-1] = False  # a scene without agents
    return dict(
        bev=torch.randn(b, 4, 25, 25, generator=gen),
        agent_tokens=torch.randn(b, 5, 8, generator=gen),
        agent_mask=mask,
        ego_state=torch.randn(b, 4, generator=gen),
    )


def test_kmeans_finds_the_manoeuvres():
    anchors = kmeans_anchors(_futures(), 3)
    ends = anchors[:, -1, 1].sort().values
    assert torch.allclose(ends, torch.tensor([-19.2, 0.0, 19.2]), atol=0.3)
    with pytest.raises(ValueError, match="at least k=5"):
        kmeans_anchors(_futures()[:4], 5)
    bad = _futures()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        kmeans_anchors(bad, 3)


@pytest.mark.parametrize("diffusion", [True, False])
def test_every_parameter_gets_a_gradient(diffusion):
    p = _planner(diffusion)
    p.loss(_futures()[:3], **_inputs()).backward()
    assert not [n for n, q in p.named_parameters() if q.grad is None or not torch.isfinite(q.grad).all()]


def test_a_fresh_planner_returns_its_anchors_whatever_the_noise():
    # the offset heads start at zero and the first layer's estimate is its anchor
    p = _planner()
    out = p.plan(**_inputs(), generator=torch.Generator().manual_seed(3))
    assert torch.allclose(out.trajectories, p.anchors.expand(3, -1, -1, -1), atol=1e-4)
    twin = _planner(diffusion=False).plan(**_inputs())
    assert torch.allclose(twin.trajectories, _planner(False).anchors.expand(3, -1, -1, -1), atol=1e-5)


def test_the_first_estimate_is_the_anchor_not_the_noisy_sample():
    p = _planner()
    with torch.no_grad():
        for layer in p.layers:
            layer.offset[-1].bias.fill_(0.1)  # every layer moves every point by 0.1 x coord_scale
        x = p.anchors[None].expand(3, -1, -1, -1) / p.config.coord_scale
        noisy = x + 0.3 * torch.randn(x.shape, generator=torch.Generator().manual_seed(0))
        out = p.decode(noisy, torch.full((3,), 40), **{k: v for k, v in _inputs().items()})
    step = 0.1 * p.config.coord_scale
    assert torch.allclose(out.layers[0][0], p.anchors + step, atol=1e-4)
    assert torch.allclose(out.layers[1][0], p.anchors + 2 * step, atol=1e-4)


def test_every_step_feeds_the_network_the_current_sample(monkeypatch):
    p = _planner(inference_steps=3)
    seen = []
    real = p.decode

    def shrink(x, t, *args):
        seen.append((x.clone(), int(t[0])))
        out = real(x, t, *args)
        return type(out)(0.5 * x * p.config.coord_scale, out.logits, out.layers)  # x0_hat = x / 2

    monkeypatch.setattr(p, "decode", shrink)
    p.plan(**_inputs())
    grid = p.truncation.inference_timesteps(3).tolist()
    assert [t for _, t in seen] == grid[:-1]
    sigma = p.schedule.sigma(torch.tensor(grid)).float()
    for (x, _), (nxt, _), s_t, s_s in zip(seen[:-1], seen[1:], sigma[:-1], sigma[1:]):
        x0 = 0.5 * x
        assert torch.allclose(nxt, x0 + s_s / s_t * (x - x0), atol=1e-5)  # DDIM from the current state
        assert not torch.allclose(nxt, seen[0][0])


def test_the_bev_is_read_where_the_trajectory_is():
    p = _planner()
    bev = torch.zeros(1, 4, 25, 25)
    point = torch.tensor([21.0, -7.0])
    row, col, _ = GRID.pixel_of(point)
    bev[0, 2, row, col] = 1.0
    centre = GRID.pixel_centres()[row, col]
    traj = centre.expand(1, 1, 8, 2)
    got = p._sample_bev(bev, traj).reshape(8, 4)
    assert torch.allclose(got[:, 2], torch.ones(8)) and got[:, [0, 1, 3]].abs().max() == 0


def test_agents_are_a_set_masked_ones_change_nothing_and_scenes_are_independent():
    p = _planner().eval()
    inputs = _inputs()
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        x = torch.randn(3, 6, 8, 2, generator=gen)
        t = torch.tensor([5, 9, 20])
        a = p.decode(x, t, *inputs.values())
        perm = dict(inputs)
        perm["agent_tokens"] = inputs["agent_tokens"][:, [4, 2, 0, 1, 3]]
        b = p.decode(x, t, *perm.values())
        masked = dict(inputs)
        masked["agent_mask"] = inputs["agent_mask"].clone()
        masked["agent_mask"][0, 4] = False
        other = dict(masked)
        other["agent_tokens"] = masked["agent_tokens"].clone()
        other["agent_tokens"][0, 4] = 1e3
        other["bev"] = masked["bev"].clone()
        other["bev"][1] = 0.0
        c, d = p.decode(x, t, *masked.values()), p.decode(x, t, *other.values())
    assert torch.allclose(a.trajectories, b.trajectories, atol=1e-5)
    assert torch.allclose(c.trajectories[[0, 2]], d.trajectories[[0, 2]], atol=1e-5)


@pytest.mark.parametrize("diffusion", [False, True])
def test_training_learns_to_pick_the_manoeuvre_the_ego_state_announces(diffusion):
    p = _planner(diffusion)
    futures = _futures()
    ego = torch.zeros(90, 4)
    ego[:, 0] = torch.tensor([0.0, 1.0, -1.0]).repeat_interleave(30)  # which way it will turn
    bev, tokens, mask = (
        torch.zeros(90, 4, 25, 25),
        torch.zeros(90, 1, 8),
        torch.zeros(90, 1, dtype=torch.bool),
    )
    gen = torch.Generator().manual_seed(0)
    before = (p.plan(bev, tokens, mask, ego, generator=gen).best() - futures).norm(dim=-1).mean()
    opt = torch.optim.Adam(p.parameters(), lr=3e-3)
    for _ in range(150):
        loss = p.loss(futures, bev, tokens, mask, ego, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = (p.plan(bev, tokens, mask, ego, generator=gen).best() - futures).norm(dim=-1).mean()
    assert after < 0.5, (before, after)


@pytest.mark.parametrize("diffusion", [False, True])
def test_training_learns_how_far_the_ego_speed_takes_it(diffusion):
    # straight plans that differ only in length: the speed's magnitude, not its direction, decides
    torch.manual_seed(0)
    speed = torch.tensor([10.0, 20.0, 30.0]).repeat_interleave(20)
    t = torch.arange(1, 9.0) * 0.5
    futures = torch.stack([speed[:, None] * t, torch.zeros(60, 8)], -1)
    cfg = PlannerConfig(bev_channels=4, agent_dim=8, num_anchors=3, hidden_dim=32, diffusion=diffusion)
    p = TruncatedDiffusionPlanner(cfg, GRID, kmeans_anchors(futures, 3))
    ego = torch.zeros(60, 4)
    ego[:, 0] = speed
    bev, tokens, mask = (
        torch.zeros(60, 4, 25, 25),
        torch.zeros(60, 1, 8),
        torch.zeros(60, 1, dtype=torch.bool),
    )
    gen = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(p.parameters(), lr=3e-3)
    for _ in range(100):
        loss = p.loss(futures, bev, tokens, mask, ego, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = p.plan(bev, tokens, mask, ego, generator=gen)
    assert (
        out.logits.argmax(-1) == (p.anchors[None, :, -1, 0] - futures[:, None, -1, 0]).abs().argmin(-1)
    ).all()
    assert (out.best() - futures).norm(dim=-1).mean() < 1.0


def test_bad_inputs_name_the_argument():
    p = _planner()
    inputs = _inputs()
    with pytest.raises(ValueError, match=r"bev must have shape \(B, 4, 25, 25\)"):
        p.plan(**{**inputs, "bev": inputs["bev"][:, :, :10]})
    with pytest.raises(ValueError, match="ego_state"):
        p.plan(**{**inputs, "ego_state": inputs["ego_state"][:, :2]})
    with pytest.raises(ValueError, match="future must be finite"):
        p.loss(torch.full((3, 8, 2), float("nan")), **inputs)
    with pytest.raises(ValueError, match="anchors must have shape"):
        TruncatedDiffusionPlanner(p.config, GRID, torch.zeros(5, 8, 2))
    with pytest.raises(ValueError, match="inference_steps"):
        PlannerConfig(inference_steps=60)
