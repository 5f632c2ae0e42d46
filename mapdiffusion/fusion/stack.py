"""The whole stack on planning samples: raster + scene graph (+ BEV) → U → the planner.

:class:`FusionPlanner` holds a :class:`~mapdiffusion.fusion.bev_fusion.BEVFusion` and a
:class:`~mapdiffusion.fusion.planner.TruncatedDiffusionPlanner`; :func:`stack_inputs` turns a
batch of :class:`~mapdiffusion.data.planning.PlanningSamples` and one map (the ground truth, an
online map, or an online map refined by ``MapDiffusion`` first) into the raster, the graph, the
agent tokens and the ego state. Agents are tokens of ``[x, y, cos ψ, sin ψ, vx, vy, length,
width] / scale`` now; the ego state is its velocity now and its acceleration over the last
0.5 s, ``[vx, vy, ax, ay] / EGO_SCALE`` (m/s, m/s²).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from mapdiffusion.fusion.bev_fusion import BEVFusion
from mapdiffusion.fusion.planner import PlannerConfig, PlanOutput, TruncatedDiffusionPlanner
from mapdiffusion.fusion.raster import RasterConfig, Rasteriser
from mapdiffusion.fusion.scene_graph import batch_graphs, build_scene_graph

AGENT_TOKEN = 8
TOKEN_SCALE = torch.tensor([10.0, 10.0, 1.0, 1.0, 10.0, 10.0, 5.0, 5.0])
EGO_SCALE = torch.tensor([10.0, 10.0, 5.0, 5.0])
"""The ego state ``[vx, vy, ax, ay]`` (m/s, m/s²) is divided by this."""
ACC_STEPS = 5


@dataclass
class StackInputs:
    """One batch: ``raster`` ``(B, C, H, W)``, ``graph`` (a ``Batch``), ``agent_tokens`` ``(B, A, 8)``,
    ``agent_mask`` ``(B, A)``, ``ego_state`` ``(B, 4)``."""

    raster: torch.Tensor | None
    graph: object | None
    agent_tokens: torch.Tensor
    agent_mask: torch.Tensor
    ego_state: torch.Tensor


def _velocity(history: torch.Tensor, mask: torch.Tensor, dt: float) -> torch.Tensor:
    ok = (mask[..., -1] & mask[..., -2])[..., None]
    return torch.where(
        ok, (history[..., -1, :] - history[..., -2, :]) / dt, torch.zeros_like(history[..., -1, :])
    )


def _batch(samples, idx: np.ndarray, dt: float):
    s = samples
    t = lambda a: torch.as_tensor(a[idx])  # noqa: E731
    ego_hist = t(s.ego_history)
    a_hist, a_mask = t(s.agents_history), t(s.agents_history_mask)
    ones = torch.ones(len(idx), ego_hist.shape[1], dtype=torch.bool)
    agents = torch.cat([ego_hist[:, None], a_hist], 1)
    heading = torch.cat([t(s.ego_history_heading)[:, None], t(s.agents_history_heading)], 1)
    amask = torch.cat([ones[:, None], a_mask], 1)
    size = torch.cat([t(s.ego_size)[:, None], t(s.agent_size)], 1)
    return agents, heading, amask, size, _velocity(agents, amask, dt)


def scene_graphs(
    samples, idx: np.ndarray, map_points: torch.Tensor, map_mask: torch.Tensor, dt: float = 0.1
) -> list:
    """The scene graph of each of samples ``idx`` (the ego first among its agents) on the map
    ``map_points`` / ``map_mask`` (``(len(idx), N, P, 2)`` / ``(len(idx), N)``, tensors: a refined map
    keeps its gradient into the graph's node features)."""
    agents, heading, amask, size, vel = _batch(samples, idx, dt)
    cls = torch.as_tensor(samples.classes[idx])
    now = amask[..., -1]
    return [
        build_scene_graph(
            map_points[i][map_mask[i]],
            cls[i][map_mask[i]],
            agents[i, now[i], -1],
            heading[i, now[i], -1],
            vel[i, now[i]],
            size[i, now[i]],
        )
        for i in range(len(idx))
    ]


def stack_inputs(
    samples,
    idx: np.ndarray,
    map_points: np.ndarray,
    map_mask: np.ndarray,
    raster: Rasteriser | None,
    graph: bool,
    dt: float = 0.1,
) -> StackInputs:
    """The stack's inputs for samples ``idx`` with the map ``map_points`` / ``map_mask``
    (``(S, N, P, 2)`` / ``(S, N)``, e.g. ``samples.gt``); ``raster=None`` / ``graph=False`` leave a
    branch out."""
    s = samples
    t = lambda a: torch.as_tensor(a[idx])  # noqa: E731
    pts, mask, cls = t(map_points), t(map_mask), t(s.classes)
    agents, heading, amask, size, vel = _batch(s, idx, dt)
    image = raster(pts, mask, cls, agents, heading, size, amask) if raster is not None else None
    graphs = batch_graphs(scene_graphs(s, idx, pts, mask, dt)) if graph else None
    a_mask = amask[:, 1:]
    pos, yaw = agents[:, 1:, -1], heading[:, 1:, -1]
    tokens = (
        torch.cat([pos, yaw.cos()[..., None], yaw.sin()[..., None], vel[:, 1:], t(s.agent_size)], -1)
        / TOKEN_SCALE
    )
    tokens = tokens.masked_fill(~a_mask[..., -1:].expand_as(tokens), 0.0)
    ego_hist = agents[:, 0]
    v_now = vel[:, 0]
    back = min(ACC_STEPS, ego_hist.shape[1] - 2)  # acceleration over 0.5 s: a 0.1 s one is noise
    v_before = (ego_hist[:, -1 - back] - ego_hist[:, -2 - back]) / dt
    ego_state = torch.cat([v_now, (v_now - v_before) / (back * dt)], -1) / EGO_SCALE
    return StackInputs(image, graphs, tokens, a_mask[..., -1], ego_state)


class FusionPlanner(nn.Module):
    """BEV fusion then the planner.

    Args:
        raster: the raster grid; planner: the planner's config (its ``bev_channels`` is U's width
            and ``agent_dim`` must be 8); anchors: ``(K, F, 2)`` m.
        use_raster, use_graph: the branches (the ablations leave one out).
        bev_channels: channels of a BEV input (a camera stand-in), None for none.
    """

    def __init__(
        self,
        raster: RasterConfig,
        planner: PlannerConfig,
        anchors: torch.Tensor,
        num_points: int,
        use_raster: bool = True,
        use_graph: bool = True,
        bev_channels: int | None = None,
        hidden_dim: int = 32,
        stride: int = 4,
    ) -> None:
        super().__init__()
        if planner.agent_dim != AGENT_TOKEN:
            raise ValueError(
                f"planner.agent_dim must be {AGENT_TOKEN} (the agent token), got {planner.agent_dim}"
            )
        self.fusion = BEVFusion(
            raster,
            planner.bev_channels,
            raster_channels=6 if use_raster else None,
            graph_points=num_points if use_graph else None,
            bev_channels=bev_channels,
            hidden_dim=hidden_dim,
            stride=stride,
        )
        self.planner = TruncatedDiffusionPlanner(planner, self.fusion.grid, anchors)

    def bev(self, inputs: StackInputs, bev: torch.Tensor | None = None) -> torch.Tensor:
        return self.fusion(inputs.raster, inputs.graph, bev, num_scenes=inputs.agent_tokens.shape[0])

    def loss(self, inputs: StackInputs, future: torch.Tensor, bev=None, generator=None) -> torch.Tensor:
        u = self.bev(inputs, bev)
        return self.planner.loss(
            future, u, inputs.agent_tokens, inputs.agent_mask, inputs.ego_state, generator
        )

    @torch.no_grad()
    def plan(self, inputs: StackInputs, bev=None, generator=None) -> PlanOutput:
        u = self.bev(inputs, bev)
        return self.planner.plan(u, inputs.agent_tokens, inputs.agent_mask, inputs.ego_state, generator)
