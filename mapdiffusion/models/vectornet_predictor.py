"""A small VectorNet trajectory predictor: map and agent-history polylines in, K modes out.

Map polylines and agent-history polylines go through their own :class:`PolylineSubgraph`, then
one :class:`GlobalGraph` over all polylines of a scene; the target agent's global feature,
concatenated with its own subgraph feature, is decoded by an MLP into ``K`` future trajectories
and their confidence logits (the multi-modal head used with VectorNet by TNT / DenseTNT-style
predictors, here direct regression). Trained with :func:`trajectory_loss`: winner-takes-all Huber
regression of the best mode plus cross-entropy of its confidence.

Everything happens in each scene's own frame (origin and heading of the target agent, see
:mod:`mapdiffusion.models.vectornet`); trajectories are returned in the input frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from mapdiffusion.models.vectornet import (
    COORD_DIMS,
    GlobalGraph,
    PolylineSubgraph,
    check_scene_frame,
    check_vectors,
    normalise_vectors,
)
from mapdiffusion.models.vectornet_layout import check_index


@dataclass(frozen=True)
class VectorNetPredictorConfig:
    """Configuration of :class:`VectorNetPredictor`; JSON-serialisable.

    Args:
        map_vector_dim: width of a map vector row (4 coordinates, attributes, polyline id).
        agent_vector_dim: width of an agent-history vector row (same layout).
        future_steps: ``T``, future positions predicted per mode.
        num_modes: ``K``, trajectory hypotheses per target.
        hidden_dim: feature width ``H``; even.
        num_subgraph_layers: layers of each polyline subgraph.
        num_global_layers: global attention layers.
        num_heads: global attention heads.
        coord_scale: length (m) mapped to 1 inside the network.
        decoder: ``"regress"`` (an MLP regresses the ``K`` paths) or ``"targets"`` (map-anchored
            end points, :class:`~mapdiffusion.models.target_decoder.TargetDecoder`, on the map
            rows marked by ``centreline_column``).
        centreline_column: with ``"targets"``, the map-row attribute column (an index into the
            row, ``>= 4``) that is above 0.5 on lane-centreline rows, e.g. a class one-hot's.
        nms_radius: with ``"targets"``, kept end points are at least this far apart (m).
    """

    map_vector_dim: int
    agent_vector_dim: int
    future_steps: int = 30
    num_modes: int = 6
    hidden_dim: int = 64
    num_subgraph_layers: int = 3
    num_global_layers: int = 1
    num_heads: int = 1
    coord_scale: float = 10.0
    decoder: str = "regress"
    centreline_column: int | None = None
    nms_radius: float = 2.0

    def __post_init__(self) -> None:
        if self.decoder not in ("regress", "targets"):
            raise ValueError(f"decoder must be one of ('regress', 'targets'), got {self.decoder!r}")
        if self.decoder == "targets" and not (
            self.centreline_column is not None
            and COORD_DIMS <= self.centreline_column < self.map_vector_dim - 1
        ):
            raise ValueError(
                "decoder 'targets' needs centreline_column, an attribute column of the map rows in "
                f"[{COORD_DIMS}, {self.map_vector_dim - 1}), got {self.centreline_column}"
            )
        for name in ("map_vector_dim", "agent_vector_dim"):
            if getattr(self, name) < COORD_DIMS + 1:
                raise ValueError(
                    f"{name} must be >= 5 (4 coordinates + polyline id), got {getattr(self, name)}"
                )
        for name in ("future_steps", "num_modes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TrajectoryPrediction:
    """Attributes:
    trajectories: ``(B, K, T, 2)`` future positions (m) of each scene's target, input frame.
    logits: ``(B, K)`` unnormalised mode confidences.
    """

    trajectories: torch.Tensor
    logits: torch.Tensor

    @property
    def probabilities(self) -> torch.Tensor:
        """``(B, K)`` mode probabilities."""
        return self.logits.softmax(-1)


class VectorNetPredictor(nn.Module):
    """Predict K future trajectories of one target agent per scene (see the module docstring).

    Args:
        config: the :class:`VectorNetPredictorConfig`.

    Shapes:
        map_vectors ``(V, D_map)``, map_polyline_index ``(V,)``, map_polyline_batch ``(L,)``;
        agent_vectors ``(U, D_agent)``, agent_polyline_index ``(U,)``, agent_polyline_batch
        ``(M,)``; target_polyline ``(B,)``; origin ``(B, 2)``; heading ``(B,)``.
    """

    def __init__(self, config: VectorNetPredictorConfig) -> None:
        super().__init__()
        self.config = config
        h = config.hidden_dim
        self.map_subgraph = PolylineSubgraph(config.map_vector_dim - 1, h, config.num_subgraph_layers)
        self.agent_subgraph = PolylineSubgraph(config.agent_vector_dim - 1, h, config.num_subgraph_layers)
        self.global_graph = GlobalGraph(h, config.num_heads, config.num_global_layers)
        if config.decoder == "targets":
            from mapdiffusion.models.target_decoder import TargetDecoder

            self.targets = TargetDecoder(
                h, config.future_steps, config.num_modes, 4, nms_radius=config.nms_radius, context_dim=2 * h
            )
            return
        out = config.num_modes * (2 * config.future_steps + 1)
        self.decoder = nn.Sequential(nn.Linear(2 * h, h), nn.LayerNorm(h), nn.ReLU(), nn.Linear(h, out))

    def forward(
        self,
        map_vectors: torch.Tensor,
        map_polyline_index: torch.Tensor,
        map_polyline_batch: torch.Tensor,
        agent_vectors: torch.Tensor,
        agent_polyline_index: torch.Tensor,
        agent_polyline_batch: torch.Tensor,
        target_polyline: torch.Tensor,
        origin: torch.Tensor | None = None,
        heading: torch.Tensor | None = None,
    ) -> TrajectoryPrediction:
        """Encode map and agents, decode the target's modes.

        Args:
            map_vectors: map vector rows (m); a scene may have no map polylines.
            map_polyline_index: map polyline of every map row.
            map_polyline_batch: scene of every map polyline.
            agent_vectors: agent-history vector rows (m).
            agent_polyline_index: agent polyline of every agent row.
            agent_polyline_batch: scene of every agent polyline.
            target_polyline: the agent polyline (index into ``agent_polyline_batch``) of each
                scene's target; its length is the batch size ``B``.
            origin: per-scene frame centre (m), normally the target's current position.
            heading: per-scene frame yaw (rad), normally the target's current heading.

        Returns:
            A :class:`TrajectoryPrediction` in the input frame.

        Raises:
            TypeError, ValueError: malformed inputs, or a target outside its scene.
        """
        cfg = self.config
        map_vectors, map_index, map_batch = check_vectors(
            "map_", map_vectors, map_polyline_index, map_polyline_batch, cfg.map_vector_dim
        )
        agent_vectors, agent_index, agent_batch = check_vectors(
            "agent_", agent_vectors, agent_polyline_index, agent_polyline_batch, cfg.agent_vector_dim
        )
        target = check_index("target_polyline", target_polyline, "(B,)")
        b = target.numel()
        if b and (int(target.min()) < 0 or int(target.max()) >= agent_batch.numel()):
            raise ValueError(f"target_polyline values must lie in [0, M={agent_batch.numel()})")
        if not torch.equal(agent_batch[target], torch.arange(b, device=target.device)):
            raise ValueError("target_polyline[b] must be an agent polyline of scene b for every b")
        for name, batch in (("map_polyline_batch", map_batch), ("agent_polyline_batch", agent_batch)):
            if batch.numel() and (int(batch.min()) < 0 or int(batch.max()) >= b):
                raise ValueError(f"{name} values must lie in [0, B={b}) (B = len(target_polyline))")
        check_scene_frame(origin, heading, b, agent_vectors)
        if map_vectors.dtype != agent_vectors.dtype:
            raise TypeError(f"map_vectors is {map_vectors.dtype} but agent_vectors is {agent_vectors.dtype}")

        scale = cfg.coord_scale
        map_x = normalise_vectors(map_vectors, map_batch[map_index], origin, heading, scale)
        agent_x = normalise_vectors(agent_vectors, agent_batch[agent_index], origin, heading, scale)
        map_pl = self.map_subgraph(map_x, map_index, map_batch.numel())
        agent_pl = self.agent_subgraph(agent_x, agent_index, agent_batch.numel())
        nodes = self.global_graph(torch.cat([map_pl, agent_pl]), torch.cat([map_batch, agent_batch]), b)
        target_row = map_batch.numel() + target
        context = torch.cat([nodes[target_row], agent_pl[target]], dim=-1)
        k, t = cfg.num_modes, cfg.future_steps
        if cfg.decoder == "targets":
            prediction = self._decode_targets(
                context, map_x, map_index, map_batch, nodes, agent_x, agent_index, agent_batch.numel(), target
            )
            traj, logits = prediction.trajectories, prediction.logits
        else:
            out = self.decoder(context)
            traj = rearrange(out[:, : k * t * 2], "b (k t c) -> b k t c", k=k, c=2) * scale
            logits = out[:, k * t * 2 :]
        if heading is not None:  # back from the scene frame: rotate by +heading
            cos, sin = heading.cos()[:, None, None], heading.sin()[:, None, None]
            x, y = traj[..., 0], traj[..., 1]
            traj = torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)
        if origin is not None:
            traj = traj + origin[:, None, None, :]
        if cfg.decoder == "targets":
            return dataclasses.replace(prediction, trajectories=traj)
        return TrajectoryPrediction(traj, logits)

    def _decode_targets(
        self, context, map_x, map_index, map_batch, nodes, agent_x, agent_index, num_agents, target
    ):
        """The target decoder in the scene frame (m): candidates on the centreline rows."""
        from mapdiffusion.models.target_decoder import vector_candidates

        scale = self.config.coord_scale
        rows = torch.cat([map_x[:, :4] * scale, map_x[:, 4:]], -1)
        lane = map_x[:, self.config.centreline_column] > 0.5
        on_map = vector_candidates(
            rows, nodes[map_index], map_batch[map_index], lane, -self.targets.min_reach
        )
        # each target's last history vector: the highest row of its polyline
        last = torch.full((num_agents,), -1, device=agent_index.device)
        last = last.scatter_reduce(
            0, agent_index, torch.arange(len(agent_index), device=agent_index.device), "amax"
        )
        step = agent_x[last[target].clamp(min=0)]
        last_step = ((step[:, 2:4] - step[:, 0:2]) * scale).masked_fill((last[target] < 0)[:, None], 0.0)
        return self.targets(context, on_map, last_step)

    def auxiliary_loss(
        self,
        prediction: TrajectoryPrediction,
        future: torch.Tensor,
        future_mask: torch.Tensor,
        origin: torch.Tensor | None = None,
        heading: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The target decoder's candidate, offset and completion losses
        (:meth:`~mapdiffusion.models.target_decoder.TargetDecoder.auxiliary_loss`), with the
        future taken into the scene frame of ``origin`` / ``heading``; zero for ``"regress"``.

        Shapes:
            future ``(B, F, 2)`` m (input frame), future_mask ``(B, F)``.
        """
        if self.config.decoder != "targets":
            return prediction.trajectories.new_zeros(())
        if origin is not None:
            future = future - origin[:, None]
        if heading is not None:
            cos, sin = heading.cos()[:, None], heading.sin()[:, None]
            x, y = future[..., 0], future[..., 1]
            future = torch.stack([cos * x + sin * y, cos * y - sin * x], -1)
        return self.targets.auxiliary_loss(prediction, future, future_mask)


@dataclass(frozen=True)
class TrajectoryLoss:
    """Attributes:
    total: scalar, ``regression + classification``.
    regression: scalar Huber loss (m) of the best mode over valid future steps.
    classification: scalar cross-entropy of the best mode's logit.
    min_ade: scalar mean over scenes of the smallest per-mode average displacement (m).
    min_fde: scalar mean over scenes of the smallest per-mode final displacement (m).
    """

    total: torch.Tensor
    regression: torch.Tensor
    classification: torch.Tensor
    min_ade: torch.Tensor
    min_fde: torch.Tensor


def trajectory_loss(
    prediction: TrajectoryPrediction,
    future: torch.Tensor,
    future_mask: torch.Tensor | None = None,
) -> TrajectoryLoss:
    """Winner-takes-all loss of a multi-modal prediction (scenes without a valid step are skipped).

    The best mode ``k*`` of a scene has the smallest average displacement over its valid future
    steps; ``regression`` is the Huber loss (δ = 1 m, summed over x, y, averaged over valid
    steps) of ``k*``, ``classification`` the cross-entropy of the logits with target ``k*``.

    Args:
        prediction: the predictor's output.
        future: ground-truth future positions (m), same frame as the prediction.
        future_mask: True where ``future`` is observed; all True when None.

    Shapes:
        future: ``(B, T, 2)``; future_mask: ``(B, T)``.

    Raises:
        ValueError: ``future`` or ``future_mask`` does not match the prediction's ``(B, T)``.
    """
    traj = prediction.trajectories
    b, _, t, _ = traj.shape
    if future.shape != (b, t, 2):
        raise ValueError(f"future must have shape (B={b}, T={t}, 2) in m, got {tuple(future.shape)}")
    if future_mask is None:
        future_mask = torch.ones(b, t, dtype=torch.bool, device=future.device)
    if future_mask.shape != (b, t) or future_mask.dtype != torch.bool:
        raise ValueError(
            f"future_mask must be a bool tensor of shape (B={b}, T={t}), got {tuple(future_mask.shape)}"
        )
    future = future.masked_fill(~future_mask[..., None], 0.0)  # unobserved steps may hold NaN
    valid = future_mask.to(traj.dtype)
    steps = valid.sum(-1)
    scene_ok = steps > 0
    dist = (traj - future[:, None]).norm(dim=-1)  # (B, K, T)
    ade = (dist * valid[:, None]).sum(-1) / steps.clamp(min=1)[:, None]
    best = ade.detach().argmin(-1)
    last = (future_mask * torch.arange(t, device=future.device)).argmax(-1)
    fde = dist.gather(2, last[:, None, None].expand(b, dist.shape[1], 1))[..., 0]
    chosen = traj[torch.arange(b, device=traj.device), best]
    huber = F.huber_loss(chosen, future, reduction="none", delta=1.0).sum(-1)
    per_scene = (huber * valid).sum(-1) / steps.clamp(min=1)
    num = scene_ok.sum().clamp(min=1)
    weight = scene_ok.to(traj.dtype)
    regression = (per_scene * weight).sum() / num
    ce = F.cross_entropy(prediction.logits, best, reduction="none")
    classification = (ce * weight).sum() / num
    min_ade = (ade.min(-1).values * weight).sum() / num
    min_fde = (fde.min(-1).values * weight).sum() / num
    return TrajectoryLoss(
        regression + classification, regression, classification, min_ade.detach(), min_fde.detach()
    )
