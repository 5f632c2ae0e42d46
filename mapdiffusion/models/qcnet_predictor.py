"""A small QCNet-style trajectory predictor: map encoder, agent encoder, multimodal decoder.

Agent-centred, one target agent per scene: the map graph and the history are in the agent's
frame (origin at its position now, x along its heading now), so the relative encodings QCNet
computes between every pair of frames reduce to encodings relative to the agent.

* map: :class:`~mapdiffusion.models.QCNetMapEncoder` (pt2pl then pl2pl attention) gives a
  feature per polygon. It is a submodule, so :func:`mapdiffusion.adapters.qcnet.wrap_map_encoder`
  hooks it exactly as it would upstream QCNet's;
* agent: every history step is a token of its motion vector, heading and position
  (:class:`FourierEmbedding` of ``[|Δp|, ∠(heading, Δp), |p|, ∠p, heading]``) plus a step
  embedding; temporal self-attention; then agent-to-map attention (a2m) over the scene's
  polygons with the polygon's pose relative to the agent, ``[distance, angle, Δheading]``, as
  the edge embedding (QCNet's relative encoding);
* decoder, ``"regress"``: ``K`` mode queries (agent feature + mode embedding) attend to the
  polygons (pl2m, same edge embedding), to the history tokens (t2m) and to each other (m2m), then
  an MLP regresses each mode's ``F`` future positions (as cumulative displacements) and a
  confidence;
* decoder, ``"targets"``: :class:`~mapdiffusion.models.target_decoder.TargetDecoder` scores
  candidate end points on the map's centrelines and on a fixed grid, and completes a path to each
  of the ``K`` best (TNT), so the map decides where the modes end.

Trained with :func:`~mapdiffusion.models.vectornet_predictor.trajectory_loss` (winner-takes-all
Huber + confidence cross-entropy), the same loss as :class:`VectorNetPredictor`, plus
:meth:`QCNetPredictor.auxiliary_loss` (zero for ``"regress"``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from einops import rearrange, repeat
from torch import nn
from torch_geometric.data import Batch, HeteroData

from mapdiffusion.models.angles import wrap_angle
from mapdiffusion.models.attention_layer import AttentionLayer
from mapdiffusion.models.fourier_embedding import FourierEmbedding
from mapdiffusion.models.qcnet_fields import dataset_vocabulary
from mapdiffusion.models.qcnet_map_encoder import QCNetMapEncoder
from mapdiffusion.models.target_decoder import TargetDecoder, TargetPrediction, centreline_candidates
from mapdiffusion.models.vectornet_predictor import TrajectoryPrediction
from mapdiffusion.models.weight_init import weight_init

DECODERS = ("regress", "targets")


@dataclass(frozen=True)
class QCNetPredictorConfig:
    """Configuration of :class:`QCNetPredictor`; JSON-serialisable.

    Args:
        history_steps: ``H``; the history has ``H + 1`` rows, the last one now.
        future_steps: ``F``, future positions predicted per mode.
        num_modes: ``K``, trajectory hypotheses per target.
        hidden_dim: feature width.
        num_heads: attention heads (each ``hidden_dim // num_heads`` wide).
        num_freq_bands: Fourier frequencies per continuous input.
        num_map_layers: pt2pl + pl2pl rounds of the map encoder.
        num_dec_layers: pl2m + t2m + m2m rounds of the decoder.
        pl2pl_radius: polygon-to-polygon radius of the map encoder (m).
        a2m_radius: polygons farther than this from the agent are not attended to (m).
        dataset: the map vocabulary (``"argoverse_v2"`` or ``"nuscenes"``).
        dropout: attention dropout.
        decoder: ``"regress"`` (mode queries regress the paths) or ``"targets"`` (map-anchored
            end points, :class:`~mapdiffusion.models.target_decoder.TargetDecoder`).
        nms_radius: with ``"targets"``, kept end points are at least this far apart (m).
    """

    history_steps: int = 20
    future_steps: int = 30
    num_modes: int = 6
    hidden_dim: int = 64
    num_heads: int = 4
    num_freq_bands: int = 16
    num_map_layers: int = 1
    num_dec_layers: int = 1
    pl2pl_radius: float = 30.0
    a2m_radius: float = 50.0
    dataset: str = "argoverse_v2"
    dropout: float = 0.0
    decoder: str = "regress"
    nms_radius: float = 2.0

    def __post_init__(self) -> None:
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {self.decoder!r}")
        for name in ("history_steps", "future_steps", "num_modes", "num_map_layers", "num_dec_layers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.hidden_dim % self.num_heads:
            raise ValueError(
                f"hidden_dim ({self.hidden_dim}) must be a multiple of num_heads ({self.num_heads})"
            )

    def to_dict(self) -> dict:
        return asdict(self)


def _angle_of(v: torch.Tensor) -> torch.Tensor:
    return torch.atan2(v[..., 1], v[..., 0])


class QCNetPredictor(nn.Module):
    """Predict K future trajectories of one agent per scene (see the module docstring).

    Args:
        config: the :class:`QCNetPredictorConfig`.
    """

    def __init__(self, config: QCNetPredictorConfig) -> None:
        super().__init__()
        self.config = config
        h, heads = config.hidden_dim, config.num_heads
        self.map_encoder = QCNetMapEncoder(
            config.dataset,
            input_dim=2,
            hidden_dim=h,
            num_historical_steps=1,
            pl2pl_radius=config.pl2pl_radius,
            num_freq_bands=config.num_freq_bands,
            num_layers=config.num_map_layers,
            num_heads=heads,
            head_dim=h // heads,
            dropout=config.dropout,
        )
        self.x_a_emb = FourierEmbedding(5, h, config.num_freq_bands)
        self.step_emb = nn.Embedding(config.history_steps + 1, h)
        self.temporal = nn.TransformerEncoderLayer(
            h, heads, 4 * h, config.dropout, batch_first=True, norm_first=True
        )
        self.r_a2m_emb = FourierEmbedding(3, h, config.num_freq_bands)
        self.a2m = AttentionLayer(h, heads, h // heads, config.dropout, bipartite=True, has_pos_emb=True)
        if config.decoder == "targets":
            self._centreline_type = int(dataset_vocabulary(config.dataset).point_type["CENTERLINE"])
            self.targets = TargetDecoder(
                h, config.future_steps, config.num_modes, config.num_freq_bands, nms_radius=config.nms_radius
            )
            for module in (self.step_emb, self.a2m):
                module.apply(weight_init)
            return
        self.mode_emb = nn.Embedding(config.num_modes, h)
        self.pl2m = nn.ModuleList(
            AttentionLayer(h, heads, h // heads, config.dropout, bipartite=True, has_pos_emb=True)
            for _ in range(config.num_dec_layers)
        )
        self.t2m = nn.ModuleList(
            nn.MultiheadAttention(h, heads, config.dropout, batch_first=True)
            for _ in range(config.num_dec_layers)
        )
        self.m2m = nn.ModuleList(
            nn.TransformerEncoderLayer(h, heads, 4 * h, config.dropout, batch_first=True, norm_first=True)
            for _ in range(config.num_dec_layers)
        )
        self.t2m_norm = nn.ModuleList(nn.LayerNorm(h) for _ in range(config.num_dec_layers))
        self.to_traj = nn.Sequential(
            nn.Linear(h, h), nn.LayerNorm(h), nn.ReLU(), nn.Linear(h, 2 * config.future_steps)
        )
        # no bias on the last layer: a bias shared by all K logits cancels in the softmax
        self.to_logit = nn.Sequential(
            nn.Linear(h, h), nn.LayerNorm(h), nn.ReLU(), nn.Linear(h, 1, bias=False)
        )
        for module in (self.step_emb, self.a2m, self.mode_emb, self.to_traj, self.to_logit):
            module.apply(weight_init)

    def forward(
        self,
        map_data: HeteroData,
        history: torch.Tensor,
        history_heading: torch.Tensor,
        history_mask: torch.Tensor | None = None,
    ) -> TrajectoryPrediction:
        """Encode map and history, decode the modes.

        Args:
            map_data: a ``torch_geometric`` ``Batch`` of ``B`` QCNet map graphs (one per scene,
                e.g. :func:`~mapdiffusion.models.map_to_heterodata`), in each agent's frame (m).
            history: past positions (m), last row = now; in the agent's frame.
            history_heading: past yaws (rad), same frame.
            history_mask: True where observed; all True when None.

        Shapes:
            history: ``(B, H + 1, 2)``; history_heading, history_mask: ``(B, H + 1)``.
            Returns trajectories ``(B, K, F, 2)`` and logits ``(B, K)``.

        Raises:
            ValueError: shapes that do not match the config or each other.
            TypeError: ``map_data`` is not a ``Batch`` of ``B`` graphs.
        """
        cfg = self.config
        steps = cfg.history_steps + 1
        if history.dim() != 3 or history.shape[1:] != (steps, 2):
            raise ValueError(f"history must have shape (B, {steps}, 2) in m, got {tuple(history.shape)}")
        b = history.shape[0]
        if history_heading.shape != (b, steps):
            raise ValueError(
                f"history_heading must have shape ({b}, {steps}) in rad, got {tuple(history_heading.shape)}"
            )
        if history_mask is None:
            history_mask = torch.ones(b, steps, dtype=torch.bool, device=history.device)
        if history_mask.shape != (b, steps) or history_mask.dtype != torch.bool:
            raise ValueError(f"history_mask must be a bool tensor of shape ({b}, {steps})")
        if not isinstance(map_data, Batch) or map_data.num_graphs != b:
            got = map_data.num_graphs if isinstance(map_data, Batch) else type(map_data).__name__
            raise TypeError(f"map_data must be a torch_geometric Batch of B={b} map graphs, got {got}")

        # agent tokens over time
        # unobserved steps are zeroed (they may hold NaN) and give no motion into the next step
        history = history.masked_fill(~history_mask[..., None], 0.0)
        history_heading = history_heading.masked_fill(~history_mask, 0.0)
        motion = torch.cat([torch.zeros_like(history[:, :1]), history[:, 1:] - history[:, :-1]], dim=1)
        both = torch.cat([history_mask[:, :1], history_mask[:, 1:] & history_mask[:, :-1]], dim=1)
        motion = motion.masked_fill(~both[..., None], 0.0)
        x_a = torch.stack(
            [
                motion.norm(dim=-1),
                wrap_angle(_angle_of(motion) - history_heading),
                history.norm(dim=-1),
                _angle_of(history),
                history_heading,
            ],
            dim=-1,
        )
        tokens = self.x_a_emb(continuous_inputs=rearrange(x_a, "b t c -> (b t) c"), categorical_embs=None)
        tokens = rearrange(tokens, "(b t) h -> b t h", b=b) + self.step_emb.weight
        tokens = self.temporal(tokens, src_key_padding_mask=~history_mask)
        x_agent = tokens[:, -1]

        # map and the agent-to-map relation
        x_pl = self.map_encoder(map_data)["x_pl"][:, -1]
        pl = map_data["map_polygon"]
        pos_pl, orient_pl, scene_pl = pl["position"][:, :2], pl["orientation"], pl["batch"]
        near = pos_pl.norm(dim=-1) <= cfg.a2m_radius
        src = torch.nonzero(near).squeeze(-1)
        r = torch.stack(
            [pos_pl[src].norm(dim=-1), _angle_of(pos_pl[src]), wrap_angle(orient_pl[src])], dim=-1
        )
        r = self.r_a2m_emb(continuous_inputs=r, categorical_embs=None)
        x_agent = self.a2m((x_pl, x_agent), r, torch.stack([src, scene_pl[src]]))
        if cfg.decoder == "targets":
            on_map = centreline_candidates(map_data, x_pl, -self.targets.min_reach, self._centreline_type)
            both = history_mask[:, -1] & history_mask[:, -2]
            last_step = (history[:, -1] - history[:, -2]).masked_fill(~both[:, None], 0.0)
            return self.targets(x_agent, on_map, last_step)

        # decoder: K mode queries per scene
        k = cfg.num_modes
        queries = rearrange(x_agent[:, None] + self.mode_emb.weight, "b k h -> (b k) h")
        mode_of = scene_pl[src, None] * k + torch.arange(k, device=src.device)
        edges = torch.stack([repeat(src, "e -> (e k)", k=k), rearrange(mode_of, "e k -> (e k)")])
        r_m = repeat(r, "e h -> (e k) h", k=k)
        memory = repeat(tokens, "b t h -> (b k) t h", k=k)
        pad = repeat(~history_mask, "b t -> (b k) t", k=k)
        for pl2m, t2m, norm, m2m in zip(self.pl2m, self.t2m, self.t2m_norm, self.m2m):
            queries = pl2m((x_pl, queries), r_m, edges)
            q = norm(queries)
            queries = queries + t2m(q[:, None], memory, memory, key_padding_mask=pad)[0][:, 0]
            queries = rearrange(m2m(rearrange(queries, "(b k) h -> b k h", k=k)), "b k h -> (b k) h")
        steps_out = rearrange(self.to_traj(queries), "(b k) (f c) -> b k f c", k=k, c=2)
        trajectories = steps_out.cumsum(dim=2)
        logits = rearrange(self.to_logit(queries), "(b k) 1 -> b k", k=k)
        return TrajectoryPrediction(trajectories, logits)

    def auxiliary_loss(
        self, prediction: TrajectoryPrediction, future: torch.Tensor, future_mask: torch.Tensor
    ) -> torch.Tensor:
        """The decoder's loss beside the winner-takes-all loss: TNT's candidate, offset and
        completion terms for ``"targets"`` (:meth:`TargetDecoder.auxiliary_loss`), zero for
        ``"regress"``.

        Shapes:
            future ``(B, F, 2)`` m, future_mask ``(B, F)``.
        """
        if isinstance(prediction, TargetPrediction):
            return self.targets.auxiliary_loss(prediction, future, future_mask)
        return prediction.trajectories.new_zeros(())
