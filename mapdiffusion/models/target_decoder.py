"""Target-driven decoding: score candidate end points on the map, complete a trajectory to each.

TNT (Zhao et al., 2020) made a predictor read its map by choosing *where* to go among points of
the map: a future that ends on a lane ends near one of its centreline points. Per scene:

1. candidates ``c``: points on the map's lane centrelines (from ``-min_reach`` m along the
   heading on), each with its
   lane's heading and a feature of its element (:func:`centreline_candidates` for a QCNet map
   graph, :func:`vector_candidates` for vector rows: the start and middle of every segment), and
   a fixed polar grid in the agent's frame (radii scaled by the distance the agent would cover at
   its current speed, angles over ±90°), present with and without a map, so a scene with an
   empty map still has targets;
2. every candidate gets a logit and an offset ``δ`` from ``[agent feature, candidate feature]``;
   its target is ``c + δ``;
3. the ``K`` best targets, greedily kept at least ``nms_radius`` apart, become the modes; a
   completion MLP regresses each mode's path ``y_1..y_F`` from ``[agent feature, target]``,
   ending exactly on the target (``y_t = (t/F)·target + r_t − (t/F)·r_F``).

:meth:`TargetDecoder.auxiliary_loss` adds TNT's three terms to the host's winner-takes-all loss:
cross-entropy of the candidate logits with the candidate nearest to the true end point, the Huber
loss of that candidate's target against the true end point, and the completion of the true end
point against the true path (teacher forcing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from einops import rearrange, repeat
from torch import nn

from mapdiffusion.models.angles import wrap_angle
from mapdiffusion.models.fourier_embedding import FourierEmbedding
from mapdiffusion.models.qcnet_fields import PT2PL, PointType
from mapdiffusion.models.vectornet_predictor import TrajectoryPrediction
from mapdiffusion.models.weight_init import weight_init

SEGMENT_FRACTIONS = (0.0, 0.5)
"""Where along each centreline segment a candidate sits (fraction of the segment)."""


@dataclass(frozen=True)
class TargetPrediction(TrajectoryPrediction):
    """A :class:`TrajectoryPrediction` that keeps what the auxiliary loss needs.

    Attributes:
        context: ``(B, H)`` the agent features the candidates were scored with.
        candidates: ``(B, C, 2)`` candidate positions (m), padded; ``candidate_mask`` ``(B, C)``.
        candidate_logits: ``(B, C)``, ``-inf`` at padding; candidate_offsets: ``(B, C, 2)`` (m).
    """

    context: torch.Tensor | None = None
    candidates: torch.Tensor | None = None
    candidate_mask: torch.Tensor | None = None
    candidate_logits: torch.Tensor | None = None
    candidate_offsets: torch.Tensor | None = None


class Candidates(NamedTuple):
    """Candidate end points, flat over the batch.

    Attributes:
        position: ``(C, 2)`` m, in each scene's agent frame.
        heading: ``(C,)`` rad, the lane's direction there.
        feature: ``(C, H)`` a feature of the element each lies on (None for the grid).
        scene: ``(C,)`` the scene of each.
    """

    position: torch.Tensor
    heading: torch.Tensor
    feature: torch.Tensor | None
    scene: torch.Tensor


def centreline_candidates(
    map_data, x_pl: torch.Tensor, min_x: float, centreline_type: int = int(PointType.CENTERLINE)
) -> Candidates:
    """The centreline candidates of a QCNet map graph: the start and middle of every segment
    (``map_point.type == centreline_type``, the dataset vocabulary's ``CENTERLINE``) starting at
    ``x > min_x`` (m) along the heading, with its polygon's encoder feature. A polyline's last
    vertex is not a candidate; the offsets reach past it.

    Shapes:
        x_pl ``(N_pl, H)``; the graph's ``map_point`` fields as
        :class:`~mapdiffusion.models.QCNetMapEncoder` reads them.
    """
    pt = map_data["map_point"]
    device = x_pl.device
    ahead = pt["position"][:, 0] > min_x
    lane = torch.nonzero((pt["type"].long() == int(centreline_type)) & ahead).squeeze(-1)
    src, dst = map_data[PT2PL]["edge_index"]
    polygon = torch.zeros(pt["position"].shape[0], dtype=torch.long, device=device)
    polygon[src] = dst
    start = pt["position"][lane, :2]
    heading = pt["orientation"][lane]
    vec = pt["magnitude"][lane, None] * torch.stack([heading.cos(), heading.sin()], -1)
    frac = torch.tensor(SEGMENT_FRACTIONS, dtype=start.dtype, device=device)
    f = len(frac)
    scene = pt["batch"][lane] if "batch" in pt else torch.zeros(len(lane), dtype=torch.long, device=device)
    return Candidates(
        rearrange(start[:, None] + frac[:, None] * vec[:, None], "l f c -> (l f) c"),
        repeat(heading, "l -> (l f)", f=f),
        repeat(x_pl[polygon[lane]], "l h -> (l f) h", f=f),
        repeat(scene, "l -> (l f)", f=f),
    )


def vector_candidates(
    rows: torch.Tensor, row_feature: torch.Tensor, row_scene: torch.Tensor, lane: torch.Tensor, min_x: float
) -> Candidates:
    """The candidates of vector rows ``[x_s, y_s, x_e, y_e, ...]`` (m, the agent frame): the start
    and middle of every row where ``lane`` is True that starts ahead of ``min_x`` (m).

    Shapes:
        rows ``(V, >=4)``, row_feature ``(V, H)`` (e.g. the feature of the row's polyline),
        row_scene ``(V,)``, lane ``(V,)`` bool.
    """
    keep = torch.nonzero(lane & (rows[:, 0] > min_x)).squeeze(-1)
    start, vec = rows[keep, 0:2], rows[keep, 2:4] - rows[keep, 0:2]
    frac = torch.tensor(SEGMENT_FRACTIONS, dtype=rows.dtype, device=rows.device)
    f = len(frac)
    return Candidates(
        rearrange(start[:, None] + frac[:, None] * vec[:, None], "l f c -> (l f) c"),
        repeat(torch.atan2(vec[:, 1], vec[:, 0]), "l -> (l f)", f=f),
        repeat(row_feature[keep], "l h -> (l f) h", f=f),
        repeat(row_scene[keep], "l -> (l f)", f=f),
    )


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, out_dim)
    )


def _pad_by_scene(values: torch.Tensor, scene: torch.Tensor, b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of ``values`` grouped by ``scene`` into ``(b, C_max, ...)`` (zeros past each scene's rows)."""
    order = torch.argsort(scene, stable=True)
    scene, values = scene[order], values[order]
    counts = torch.bincount(scene, minlength=b)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(len(scene), device=scene.device) - starts[scene]
    width = int(counts.max()) if len(scene) else 0
    out = values.new_zeros((b, width, *values.shape[1:]))
    mask = torch.zeros(b, width, dtype=torch.bool, device=scene.device)
    out[scene, slot] = values
    mask[scene, slot] = True
    return out, mask


class TargetDecoder(nn.Module):
    """Score map and grid candidates, keep the ``K`` best targets, complete a path to each.

    Args:
        hidden_dim: feature width ``H`` of the candidates' element features.
        future_steps: ``F`` future positions per mode.
        num_modes: ``K``.
        num_freq_bands: Fourier frequencies per continuous input.
        grid_radii, grid_angles: the polar grid: ``grid_radii`` radii from 0 to ``grid_reach``
            times the constant-speed distance (at least ``min_reach`` m), ``grid_angles`` angles
            over [-90°, 90°].
        nms_radius: kept targets are at least this far apart (m) while enough remain.
        context_dim: width of the agent context (``hidden_dim`` when None).
    """

    def __init__(
        self,
        hidden_dim: int,
        future_steps: int,
        num_modes: int,
        num_freq_bands: int,
        grid_radii: int = 16,
        grid_angles: int = 13,
        grid_reach: float = 1.6,
        min_reach: float = 2.0,
        nms_radius: float = 2.0,
        context_dim: int | None = None,
    ) -> None:
        super().__init__()
        if grid_radii * grid_angles < num_modes:
            raise ValueError(
                f"the grid must hold at least num_modes={num_modes} targets, got "
                f"grid_radii x grid_angles = {grid_radii} x {grid_angles}"
            )
        h, ctx = hidden_dim, context_dim or hidden_dim
        self.future_steps, self.num_modes, self.nms_radius = future_steps, num_modes, nms_radius
        self.min_reach = min_reach
        self.register_buffer("grid_radius", torch.linspace(0.0, grid_reach, grid_radii), persistent=False)
        self.register_buffer(
            "grid_angle", torch.linspace(-math.pi / 2, math.pi / 2, grid_angles), persistent=False
        )
        self.cand_emb = FourierEmbedding(3, h, num_freq_bands)
        self.kind_emb = nn.Embedding(2, h)  # 0: grid, 1: map
        self.score = _mlp(ctx + h, h, 3)
        self.target_emb = FourierEmbedding(2, h, num_freq_bands)
        self.complete = _mlp(ctx + h, h, 2 * future_steps)
        for module in (self.kind_emb, self.score, self.complete):
            module.apply(weight_init)

    def grid(self, last_step: torch.Tensor) -> Candidates:
        """The fixed polar grid of every scene (see the module docstring), in the agent's frame.

        Args:
            last_step: each agent's last observed displacement over one time step (m; zero
                where unknown): the grid reaches ``grid_reach`` times ``F`` such steps.

        Shapes:
            last_step ``(B, 2)``. Returns ``B·R·A`` candidates.
        """
        b = last_step.shape[0]
        reach = (last_step.norm(dim=-1) * self.future_steps).clamp(min=self.min_reach)  # (B,) m
        radius = reach[:, None, None] * self.grid_radius[None, :, None]
        angle = self.grid_angle[None, None, :]
        grid = torch.stack([radius * angle.cos(), radius * angle.sin()], -1)  # (B, R, A, 2)
        n = grid.shape[1] * grid.shape[2]
        return Candidates(
            rearrange(grid, "b r a c -> (b r a) c"),
            repeat(self.grid_angle, "a -> (b r a)", b=b, r=len(self.grid_radius)),
            None,
            repeat(torch.arange(b, device=last_step.device), "b -> (b n)", n=n),
        )

    def forward(
        self,
        context: torch.Tensor,
        on_map: Candidates,
        last_step: torch.Tensor,
    ) -> TargetPrediction:
        """Decode ``K`` modes per scene.

        Args:
            context: agent features (after agent-to-map attention).
            on_map: the map's candidates (e.g. :func:`centreline_candidates`), in each agent's
                frame; may be empty.
            last_step: each agent's last observed displacement over one time step (m), which
                scales the grid (:meth:`grid`).

        Shapes:
            context ``(B, H)``, last_step ``(B, 2)``. Returns trajectories ``(B, K, F, 2)`` and logits ``(B, K)``.
        """
        b = context.shape[0]
        grid = self.grid(last_step)
        pos = torch.cat([on_map.position.to(last_step.dtype), grid.position])
        heading = torch.cat([on_map.heading.to(last_step.dtype), grid.heading])
        width = self.kind_emb.embedding_dim
        on_feat = (
            on_map.feature if on_map.feature is not None else context.new_zeros(len(on_map.scene), width)
        )
        feat = torch.cat([on_feat, on_feat.new_zeros(len(grid.scene), width)])
        scene = torch.cat([on_map.scene.long(), grid.scene])
        kind = torch.cat([torch.ones_like(on_map.scene), torch.zeros_like(grid.scene)]).long()
        emb = self.cand_emb(
            continuous_inputs=torch.stack(
                [pos.norm(dim=-1), torch.atan2(pos[:, 1], pos[:, 0]), wrap_angle(heading)], -1
            ),
            categorical_embs=[self.kind_emb(kind), feat],
        )
        out = self.score(torch.cat([context[scene], emb], -1))
        rows, mask = _pad_by_scene(torch.cat([pos, out], -1), scene, b)
        cand, logits, offsets = rows[..., :2], rows[..., 2], rows[..., 3:]
        logits = logits.masked_fill(~mask, -math.inf)
        targets = cand + offsets
        picks = self._select(targets.detach(), logits.detach())  # (B, K)
        arange = torch.arange(b, device=context.device)[:, None]
        chosen = targets[arange, picks]  # (B, K, 2)
        trajectories = self.completion(repeat(context, "b h -> b k h", k=self.num_modes), chosen)
        return TargetPrediction(
            trajectories,
            logits[arange, picks],
            context=context,
            candidates=cand,
            candidate_mask=mask,
            candidate_logits=logits,
            candidate_offsets=offsets,
        )

    def completion(self, context: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Paths ``(..., F, 2)`` from the origin that end on ``target`` ``(..., 2)`` (m)."""
        emb = self.target_emb(continuous_inputs=rearrange(target, "... c -> (...) c"), categorical_embs=None)
        emb = emb.reshape(*target.shape[:-1], -1)
        residual = rearrange(self.complete(torch.cat([context, emb], -1)), "... (f c) -> ... f c", c=2)
        f = self.future_steps
        share = torch.arange(1, f + 1, dtype=target.dtype, device=target.device)[:, None] / f
        return share * target[..., None, :] + residual - share * residual[..., -1:, :]

    def _select(self, targets: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """``(B, K)`` indices of the best targets, greedily ``nms_radius`` apart while any remain."""
        b = targets.shape[0]
        arange = torch.arange(b, device=targets.device)
        taken = ~torch.isfinite(logits)
        suppressed = taken.clone()
        picks = []
        for _ in range(self.num_modes):
            free = logits.masked_fill(suppressed, -math.inf)
            fallback = logits.masked_fill(taken, -math.inf)
            best = torch.where(torch.isfinite(free.max(-1).values), free.argmax(-1), fallback.argmax(-1))
            picks.append(best)
            taken[arange, best] = True
            near = (targets - targets[arange, best][:, None]).norm(dim=-1) < self.nms_radius
            suppressed |= near | taken
        return torch.stack(picks, -1)

    def auxiliary_loss(
        self, prediction: TargetPrediction, future: torch.Tensor, future_mask: torch.Tensor
    ) -> torch.Tensor:
        """TNT's candidate, offset and teacher-forced completion losses (see the module docstring).

        Only scenes whose last future step is observed count: a truncated future's last valid
        point is not where the agent is at step ``F``, so it can label no end point (the
        winner-takes-all loss still trains on it).

        Shapes:
            future ``(B, F, 2)`` m, future_mask ``(B, F)``.
        """
        b, f = future_mask.shape
        future = future.masked_fill(~future_mask[..., None], 0.0)
        valid = future_mask.to(future.dtype)
        ok = future_mask[:, -1]
        last = (future_mask * torch.arange(f, device=future.device)).argmax(-1)
        end = future[torch.arange(b, device=future.device), last]  # (B, 2)
        dist = (
            (prediction.candidates - end[:, None])
            .norm(dim=-1)
            .masked_fill(~prediction.candidate_mask, math.inf)
        )
        label = dist.argmin(-1)
        ce = F.cross_entropy(prediction.candidate_logits, label, reduction="none")
        arange = torch.arange(b, device=future.device)
        target = prediction.candidates[arange, label] + prediction.candidate_offsets[arange, label]
        offset = F.huber_loss(target, end, reduction="none", delta=1.0).sum(-1)
        path = self.completion(prediction.context, end)
        teacher = F.huber_loss(path, future, reduction="none", delta=1.0).sum(-1)
        teacher = (teacher * valid).sum(-1) / valid.sum(-1).clamp(min=1)
        per_scene = (ce + offset + teacher) * ok.to(future.dtype)
        return per_scene.sum() / ok.sum().clamp(min=1)
