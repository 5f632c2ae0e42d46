"""A truncated-diffusion planner on a fused BEV grid (DiffusionDrive-style), and its regression twin.

DiffusionDrive (Liao et al., 2025) plans from ``K`` anchor trajectories (k-means of training
ego futures) treated as samples of a truncated diffusion process: training noises every anchor
to a step ``t ∈ [1, t_trunc]`` and the decoder predicts, for each, a clean trajectory and a
score; the anchor nearest the logged future is the positive (classification) and its prediction
regresses that future (L1). Inference starts from the anchors noised at ``t_trunc`` and walks a
real multi-step DDIM grid (:meth:`~mapdiffusion.schedules.Truncation.inference_timesteps`,
:func:`~mapdiffusion.samplers.ddim`), feeding the network the current sample at every step.

In the project's scaled state (``x̃_t = x_0 + σ_t·ε``, :class:`~mapdiffusion.schedules.NoiseSchedule`)
an anchor ``a`` noised to ``t`` is ``a / s + σ_t·ε`` with ``s = coord_scale`` (m).

The cascade decoder: each anchor is a query (its noisy trajectory, the step, the ego state);
each of ``num_layers`` layers samples the BEV grid ``U`` at the query's current trajectory
points (bilinear), attends to the agents and to the other anchors, and predicts an offset. The
first layer's ``x̂_0`` is the query's own anchor plus its offset (query ``k`` always carries
anchor ``k``, through every sampler step); each later layer adds its offset to the previous
``x̂_0``. Every layer's output is supervised. (An offset on the noisy sample itself would have
to learn the noise back out: on straight plans differing only in speed it removed under half of
it in 1000 steps, where the anchor-based ``x̂_0`` was within 0.1 m in 200.)
``diffusion=False`` is the plain-regression twin: the same decoder fed the un-noised anchors at
``t = 0``, one pass.

Shapes: ``B`` scenes, ``K`` anchors, ``F`` future steps; trajectories ``(B, K, F, 2)`` m in the
ego frame (x ahead, y left).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from einops import rearrange, repeat
from torch import nn

from mapdiffusion.fusion.raster import RasterConfig
from mapdiffusion.samplers import ddim
from mapdiffusion.schedules import NoiseSchedule, Truncation


def kmeans_anchors(futures: torch.Tensor, k: int, iterations: int = 50, seed: int = 0) -> torch.Tensor:
    """``(k, F, 2)`` anchor trajectories: k-means (Lloyd, k-means++ start) of ``futures`` ``(N, F, 2)``.

    Raises:
        ValueError: fewer futures than anchors, or non-finite futures.
    """
    if futures.dim() != 3 or futures.shape[-1] != 2:
        raise ValueError(f"futures must have shape (N, F, 2) in m, got {tuple(futures.shape)}")
    if len(futures) < k:
        raise ValueError(f"need at least k={k} futures, got {len(futures)}")
    if not torch.isfinite(futures).all():
        raise ValueError("futures must be finite (drop the samples with unobserved steps)")
    x = rearrange(futures.double(), "n f c -> n (f c)")
    gen = torch.Generator().manual_seed(seed)
    centres = [x[torch.randint(len(x), (1,), generator=gen)]]
    for _ in range(1, k):
        d = torch.cdist(x, torch.cat(centres)).min(1).values ** 2
        centres.append(
            x[torch.multinomial(d / d.sum() if d.sum() > 0 else torch.ones_like(d), 1, generator=gen)]
        )
    c = torch.cat(centres)
    for _ in range(iterations):
        label = torch.cdist(x, c).argmin(1)
        for j in range(k):
            if (label == j).any():
                c[j] = x[label == j].mean(0)
    return rearrange(c, "k (f s) -> k f s", s=2).to(futures.dtype)


@dataclass(frozen=True)
class PlannerConfig:
    """Configuration of :class:`TruncatedDiffusionPlanner`; JSON-serialisable.

    Args:
        future_steps: ``F`` (8 = 4 s at 0.5 s, NAVSIM's).
        num_anchors: ``K``.
        hidden_dim, num_heads, num_layers: decoder width, attention heads, cascade layers.
        bev_channels: channels of ``U``; agent_dim: width of an agent token; ego_dim: of the ego state.
        t_trunc, num_train_timesteps: the truncation (DiffusionDrive: 50 of 1000).
        inference_steps: DDIM steps from ``t_trunc`` to 0.
        coord_scale: metres that become 1 in the diffusion state.
        diffusion: False for the plain-regression twin.
    """

    future_steps: int = 8
    num_anchors: int = 20
    hidden_dim: int = 64
    num_heads: int = 4
    num_layers: int = 2
    bev_channels: int = 32
    agent_dim: int = 32
    ego_dim: int = 4
    t_trunc: int = 50
    num_train_timesteps: int = 1000
    inference_steps: int = 2
    coord_scale: float = 10.0
    diffusion: bool = True

    def __post_init__(self) -> None:
        if self.hidden_dim % self.num_heads:
            raise ValueError(
                f"hidden_dim ({self.hidden_dim}) must be a multiple of num_heads ({self.num_heads})"
            )
        Truncation(self.t_trunc, self.num_train_timesteps)  # validates t_trunc
        if not 1 <= self.inference_steps <= self.t_trunc:
            raise ValueError(
                f"inference_steps must lie in [1, t_trunc={self.t_trunc}], got {self.inference_steps}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class PlanOutput:
    """Attributes:
    trajectories: ``(B, K, F, 2)`` m, the last layer's; logits: ``(B, K)``.
    layers: every layer's ``(trajectories, logits)``, for deep supervision.
    """

    trajectories: torch.Tensor
    logits: torch.Tensor
    layers: tuple[tuple[torch.Tensor, torch.Tensor], ...]

    def best(self) -> torch.Tensor:
        """``(B, F, 2)`` the highest-scored trajectory of each scene."""
        b = torch.arange(self.logits.shape[0], device=self.logits.device)
        return self.trajectories[b, self.logits.argmax(-1)]


def _timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    angle = t.float()[:, None] * freqs[None]
    return torch.cat([angle.cos(), angle.sin()], -1)


class _CascadeLayer(nn.Module):
    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        h = cfg.hidden_dim
        self.bev = nn.Sequential(
            nn.Linear(cfg.bev_channels * cfg.future_steps, h), nn.LayerNorm(h), nn.ReLU()
        )
        self.agents = nn.MultiheadAttention(
            h, cfg.num_heads, batch_first=True, kdim=cfg.agent_dim, vdim=cfg.agent_dim
        )
        self.norm = nn.LayerNorm(h)
        self.anchors = nn.TransformerEncoderLayer(
            h, cfg.num_heads, 2 * h, 0.0, batch_first=True, norm_first=True
        )
        self.offset = nn.Sequential(nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 2 * cfg.future_steps))
        self.score = nn.Sequential(nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 1))
        nn.init.zeros_(self.offset[-1].weight)
        nn.init.zeros_(self.offset[-1].bias)


class TruncatedDiffusionPlanner(nn.Module):
    """The planner (see the module docstring).

    Args:
        config: the :class:`PlannerConfig`.
        grid: the BEV grid ``U`` lies on (its extent and resolution; ``U``'s pixel ``(i, j)`` is
            the grid's).
        anchors: ``(K, F, 2)`` m, e.g. :func:`kmeans_anchors` of the training ego futures.
    """

    def __init__(self, config: PlannerConfig, grid: RasterConfig, anchors: torch.Tensor) -> None:
        super().__init__()
        cfg = config
        if anchors.shape != (cfg.num_anchors, cfg.future_steps, 2):
            raise ValueError(
                f"anchors must have shape ({cfg.num_anchors}, {cfg.future_steps}, 2), got {tuple(anchors.shape)}"
            )
        self.config, self.grid = cfg, grid
        self.register_buffer("anchors", anchors.float().clone())
        self.schedule = NoiseSchedule(num_train_timesteps=cfg.num_train_timesteps)
        self.truncation = Truncation(cfg.t_trunc, cfg.num_train_timesteps)
        h = cfg.hidden_dim
        # no LayerNorm on the raw inputs: it normalises away their magnitude (how far a
        # trajectory reaches, how fast the ego goes), which is what the plan depends on
        self.traj_in = nn.Sequential(nn.Linear(2 * cfg.future_steps, h), nn.ReLU(), nn.Linear(h, h))
        self.time_in = nn.Sequential(nn.Linear(h, h), nn.SiLU(), nn.Linear(h, h))
        self.ego_in = nn.Sequential(nn.Linear(cfg.ego_dim, h), nn.ReLU(), nn.Linear(h, h))
        self.layers = nn.ModuleList(_CascadeLayer(cfg) for _ in range(cfg.num_layers))

    # ------------------------------------------------------------------ decoder
    def _sample_bev(self, bev: torch.Tensor, traj: torch.Tensor) -> torch.Tensor:
        """``(B, K, F·C)`` of ``U`` read bilinearly at the trajectory points (zero outside)."""
        g = self.grid
        h, w = g.shape
        # grid_sample's x runs along the width (columns, -y), its y along the height (rows, -x)
        col = (g.left - traj[..., 1]) / g.resolution / w * 2 - 1
        row = (g.ahead - traj[..., 0]) / g.resolution / h * 2 - 1
        where = torch.stack([col, row], -1)  # (B, K, F, 2)
        out = F.grid_sample(
            bev, where.to(bev.dtype), mode="bilinear", padding_mode="zeros", align_corners=False
        )
        return rearrange(out, "b c k f -> b k (f c)")

    def decode(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        bev: torch.Tensor,
        agent_tokens: torch.Tensor,
        agent_mask: torch.Tensor,
        ego_state: torch.Tensor,
    ) -> PlanOutput:
        """The cascade on scaled states ``x`` ``(B, K, F, 2)`` at steps ``t`` ``(B,)``.

        Returns trajectories in m; ``x̂_0`` in the diffusion state is ``trajectories / coord_scale``.
        """
        cfg = self.config
        b, k = x.shape[:2]
        q = self.traj_in(rearrange(x, "b k f c -> b k (f c)"))
        q = (
            q
            + self.time_in(_timestep_embedding(t, cfg.hidden_dim))[:, None]
            + self.ego_in(ego_state)[:, None]
        )
        traj = x * cfg.coord_scale
        pad = ~agent_mask
        # a scene without agents attends to one zero token instead of to nothing
        empty = pad.all(-1)
        tokens = torch.cat([agent_tokens, agent_tokens.new_zeros(b, 1, agent_tokens.shape[-1])], 1)
        pad = torch.cat([pad, ~empty[:, None]], 1)
        layers = []
        for i, layer in enumerate(self.layers):
            q = q + layer.bev(self._sample_bev(bev, traj))
            q = q + layer.agents(layer.norm(q), tokens, tokens, key_padding_mask=pad)[0]
            q = layer.anchors(q)
            step = rearrange(layer.offset(q), "b k (f c) -> b k f c", c=2) * cfg.coord_scale
            # the first layer predicts x̂_0 as its anchor plus an offset (it does not start from
            # the noisy sample: a residual on x_t has to learn the noise back out, which it
            # does not in a planner's budget); later layers refine the previous layer's x̂_0
            traj = (self.anchors + step) if i == 0 else traj + step
            layers.append((traj, layer.score(q)[..., 0]))
        return PlanOutput(layers[-1][0], layers[-1][1], tuple(layers))

    def _check(self, bev, agent_tokens, agent_mask, ego_state) -> int:
        cfg = self.config
        b = bev.shape[0]
        if bev.dim() != 4 or bev.shape[1:] != (cfg.bev_channels, *self.grid.shape):
            raise ValueError(
                f"bev must have shape (B, {cfg.bev_channels}, {self.grid.shape[0]}, {self.grid.shape[1]}), "
                f"got {tuple(bev.shape)}"
            )
        if agent_tokens.dim() != 3 or agent_tokens.shape[0] != b or agent_tokens.shape[2] != cfg.agent_dim:
            raise ValueError(
                f"agent_tokens must have shape ({b}, A, {cfg.agent_dim}), got {tuple(agent_tokens.shape)}"
            )
        if agent_mask.shape != agent_tokens.shape[:2] or agent_mask.dtype != torch.bool:
            raise ValueError(f"agent_mask must be a bool tensor of shape {tuple(agent_tokens.shape[:2])}")
        if ego_state.shape != (b, cfg.ego_dim):
            raise ValueError(f"ego_state must have shape ({b}, {cfg.ego_dim}), got {tuple(ego_state.shape)}")
        return b

    # ------------------------------------------------------------------ training
    def loss(
        self,
        future: torch.Tensor,
        bev: torch.Tensor,
        agent_tokens: torch.Tensor,
        agent_mask: torch.Tensor,
        ego_state: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Anchor classification (cross-entropy, the anchor nearest ``future`` positive) plus the
        L1 of the positive's trajectory against ``future``, summed over the cascade's layers.

        Shapes:
            future ``(B, F, 2)`` m.
        """
        cfg = self.config
        b = self._check(bev, agent_tokens, agent_mask, ego_state)
        if future.shape != (b, cfg.future_steps, 2) or not torch.isfinite(future).all():
            raise ValueError(
                f"future must be finite with shape ({b}, {cfg.future_steps}, 2) m, got {tuple(future.shape)}"
            )
        anchors = repeat(self.anchors / cfg.coord_scale, "k f c -> b k f c", b=b)
        if cfg.diffusion:
            t = self.truncation.training_timesteps(b, generator, bev.device)
            noise = torch.randn(anchors.shape, generator=generator).to(anchors)
            x = anchors + self.schedule.sigma(t, like=anchors) * noise
        else:
            t = torch.zeros(b, dtype=torch.long, device=bev.device)
            x = anchors
        out = self.decode(x, t, bev, agent_tokens, agent_mask, ego_state)
        positive = (self.anchors[None] - future[:, None]).norm(dim=-1).mean(-1).argmin(-1)  # (B,)
        rows = torch.arange(b, device=bev.device)
        total = bev.new_zeros(())
        for traj, logits in out.layers:
            total = total + F.cross_entropy(logits, positive) + (traj[rows, positive] - future).abs().mean()
        return total

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def plan(
        self,
        bev: torch.Tensor,
        agent_tokens: torch.Tensor,
        agent_mask: torch.Tensor,
        ego_state: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> PlanOutput:
        """Denoise the anchors from ``t_trunc`` over ``inference_steps`` DDIM steps (one pass for
        the regression twin); the scores are those of the last network call."""
        cfg = self.config
        b = self._check(bev, agent_tokens, agent_mask, ego_state)
        anchors = repeat(self.anchors / cfg.coord_scale, "k f c -> b k f c", b=b)
        if not cfg.diffusion:
            return self.decode(
                anchors,
                torch.zeros(b, dtype=torch.long, device=bev.device),
                bev,
                agent_tokens,
                agent_mask,
                ego_state,
            )
        grid = self.truncation.inference_timesteps(cfg.inference_steps)
        start = int(grid[0])
        noise = torch.randn(anchors.shape, generator=generator).to(anchors)
        x = anchors + self.schedule.sigma(torch.full((b,), start, dtype=torch.long), like=anchors) * noise
        last: list[PlanOutput] = []

        def denoise(state: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            out = self.decode(state, t, bev, agent_tokens, agent_mask, ego_state)
            last[:] = [out]
            return out.trajectories / cfg.coord_scale

        sample = ddim(denoise, x, grid, self.schedule).sample
        out = last[0]
        return PlanOutput(sample * cfg.coord_scale, out.logits, out.layers)
