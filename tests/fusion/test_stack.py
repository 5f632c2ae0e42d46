"""The whole stack on planning samples: inputs, joint gradients, ablations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mapdiffusion.data.planning import PlanningConfig, scene_planning_samples
from mapdiffusion.data.sampling import PoseSampler
from mapdiffusion.data.schema import AgentType, ElementClass, MapData, Scene, Tracks
from mapdiffusion.fusion import PlannerConfig, RasterConfig, Rasteriser, kmeans_anchors
from mapdiffusion.fusion.stack import FusionPlanner, stack_inputs


def _samples():
    t = np.arange(80) * 0.1
    d = np.array([1.0, 0.0])
    pos = np.stack(
        [np.array([100.0, 0.0]) + 5.0 * t[:, None] * d, np.array([100.0, 3.5]) + 6.0 * t[:, None] * d]
    )
    tracks = Tracks(
        timestamps=t,
        position=pos,
        heading=np.zeros((2, 80)),
        velocity=np.stack([np.broadcast_to(v * d, (80, 2)) for v in (5.0, 6.0)]),
        valid=np.ones((2, 80), bool),
        type=[AgentType.VEHICLE] * 2,
        size=np.array([[4.6, 1.9], [4.5, 2.0]]),
        track_ids=["a", "b"],
        frame="f",
    )
    lane = np.array([[0.0, 0.0], [400.0, 0.0]])
    scene = Scene(
        MapData(
            [lane, lane + [0, 3.5], lane + [0, 1.75]],
            [ElementClass.CENTERLINE] * 2 + [ElementClass.DIVIDER],
            "f",
            "x",
        ),
        tracks,
        "toy",
    )
    return scene_planning_samples(
        scene, PlanningConfig(max_agents=3, sampler=PoseSampler(stride=4, min_speed=1.0))
    )


@pytest.mark.parametrize("use_raster, use_graph", [(True, True), (True, False), (False, True)])
def test_the_stack_trains_jointly_and_each_branch_can_be_left_out(use_raster, use_graph):
    s = _samples()
    torch.manual_seed(0)
    cfg = PlannerConfig(agent_dim=8, bev_channels=8, hidden_dim=16, num_anchors=4, num_heads=2)
    raster = Rasteriser(RasterConfig())
    model = FusionPlanner(
        raster.config,
        cfg,
        kmeans_anchors(torch.as_tensor(s.ego_future), 4),
        s.gt.shape[2],
        use_raster,
        use_graph,
        hidden_dim=8,
    )
    idx = np.arange(min(4, len(s)))
    inputs = stack_inputs(s, idx, s.gt, s.gt_mask, raster if use_raster else None, use_graph)
    assert (
        inputs.agent_tokens.shape == (len(idx), 3, 8)
        and inputs.agent_mask[:, 0].all()
        and not inputs.agent_mask[:, 1:].any()
    )
    # 5 m/s ahead, no acceleration, in units of EGO_SCALE
    from mapdiffusion.fusion.stack import EGO_SCALE

    expected = torch.tensor([5.0, 0.0, 0.0, 0.0]) / EGO_SCALE
    assert torch.allclose(inputs.ego_state, expected.expand_as(inputs.ego_state), atol=1e-3)
    model.loss(inputs, torch.as_tensor(s.ego_future[idx])).backward()
    assert not [n for n, p in model.named_parameters() if p.grad is None]
    plan = model.plan(inputs)
    assert plan.best().shape == (len(idx), 8, 2)


def test_the_map_reaches_the_plan():
    s = _samples()
    torch.manual_seed(0)
    cfg = PlannerConfig(
        agent_dim=8, bev_channels=8, hidden_dim=16, num_anchors=4, num_heads=2, diffusion=False
    )
    raster = Rasteriser(RasterConfig())
    model = FusionPlanner(
        raster.config, cfg, kmeans_anchors(torch.as_tensor(s.ego_future), 4), s.gt.shape[2], hidden_dim=8
    )
    for p in model.planner.parameters():  # let the (zero-started) offsets respond
        torch.nn.init.normal_(p, 0.0, 0.1) if p.dim() > 1 else None
    idx = np.arange(2)
    moved = s.gt.copy()
    moved[..., 1] += 2.0
    a = model.plan(stack_inputs(s, idx, s.gt, s.gt_mask, raster, True))
    b = model.plan(stack_inputs(s, idx, moved, s.gt_mask, raster, True))
    assert not torch.allclose(a.trajectories, b.trajectories, atol=1e-4)


def test_the_example_runs_end_to_end_on_real_scenes(shared_data):
    import subprocess
    import sys
    from pathlib import Path

    example = Path(__file__).resolve().parents[2] / "examples" / "fusion_planner.py"
    out = subprocess.run(
        [
            sys.executable,
            str(example),
            "--data",
            str(shared_data),
            "--scenes",
            "1",
            "--steps",
            "2",
            "--batch",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout
    assert "| constant velocity |" in out and "| fusion planner (gt map) |" in out
