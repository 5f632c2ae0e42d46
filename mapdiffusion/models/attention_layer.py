"""QCNet's gated graph attention block with relative positional embeddings, in plain torch."""

from __future__ import annotations

import torch
from einops import rearrange
from torch import nn

from mapdiffusion.graph import scatter_softmax, scatter_sum
from mapdiffusion.models.weight_init import weight_init


class AttentionLayer(nn.Module):
    r"""Pre-norm multi-head attention over graph edges, gated update, then a feed-forward block.

    For an edge :math:`j \to i` with relative embedding :math:`r_{ij}` (``edge_index[0] = j`` is the
    source, ``edge_index[1] = i`` the target, as PyG's ``source_to_target`` flow):

    .. math::
        k_{ij} = W_k x_j + W_{kr} r_{ij},\quad v_{ij} = W_v x_j + W_{vr} r_{ij},\quad
        \alpha_{ij} = \mathrm{softmax}_{j \in \mathcal{N}(i)}\big(q_i \cdot k_{ij} / \sqrt{d}\big),

    .. math::
        m_i = \sum_j \alpha_{ij} v_{ij},\quad g_i = \sigma(W_g [m_i, x_i]),\quad
        a_i = W_o\big(m_i + g_i \odot (W_s x_i - m_i)\big),

    then ``x = x_dst + attn_postnorm(a)`` and ``x = x + ff_postnorm(ff_mlp(ff_prenorm(x)))``, with
    :math:`x_i, x_j` the pre-normed target and source features. Targets without incoming edges
    get :math:`m_i = 0`. Attribute names and layouts match upstream QCNet's
    ``layers.AttentionLayer`` (a PyG ``MessagePassing`` there), so state dicts are interchangeable
    and forward hooks see the same arguments.

    Args:
        hidden_dim: feature width ``H`` of nodes and relative embeddings.
        num_heads: attention heads.
        head_dim: width ``d`` of each head.
        dropout: dropout rate on attention weights and inside the feed-forward block.
        bipartite: sources and targets are different node sets with their own pre-norms.
        has_pos_emb: edges carry a relative embedding ``r``.
    """

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int,
        head_dim: int,
        dropout: float,
        bipartite: bool,
        has_pos_emb: bool,
    ) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.has_pos_emb = has_pos_emb
        self.scale = head_dim**-0.5
        inner = head_dim * num_heads
        self.to_q = nn.Linear(hidden_dim, inner)
        self.to_k = nn.Linear(hidden_dim, inner, bias=False)
        self.to_v = nn.Linear(hidden_dim, inner)
        if has_pos_emb:
            self.to_k_r = nn.Linear(hidden_dim, inner, bias=False)
            self.to_v_r = nn.Linear(hidden_dim, inner)
        self.to_s = nn.Linear(hidden_dim, inner)
        self.to_g = nn.Linear(inner + hidden_dim, inner)
        self.to_out = nn.Linear(inner, hidden_dim)
        self.attn_drop = nn.Dropout(dropout)
        self.ff_mlp = nn.Sequential(
            nn.Linear(hidden_dim, hidden_dim * 4),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden_dim * 4, hidden_dim),
        )
        self.attn_prenorm_x_src = nn.LayerNorm(hidden_dim)
        self.attn_prenorm_x_dst = nn.LayerNorm(hidden_dim) if bipartite else self.attn_prenorm_x_src
        if has_pos_emb:
            self.attn_prenorm_r = nn.LayerNorm(hidden_dim)
        self.attn_postnorm = nn.LayerNorm(hidden_dim)
        self.ff_prenorm = nn.LayerNorm(hidden_dim)
        self.ff_postnorm = nn.LayerNorm(hidden_dim)
        self.apply(weight_init)

    def forward(
        self,
        x: torch.Tensor | tuple[torch.Tensor, torch.Tensor],
        r: torch.Tensor | None,
        edge_index: torch.Tensor,
    ) -> torch.Tensor:
        """Update the target nodes from their incoming edges.

        Args:
            x: node features, or ``(x_src, x_dst)`` for a bipartite layer.
            r: relative embedding of every edge, or ``None``.
            edge_index: edges, row 0 the source and row 1 the target.

        Shapes:
            x: ``(N, H)`` or ``((N_src, H), (N_dst, H))``; r: ``(E, H)``; edge_index: ``(2, E)``.
            Returns ``(N_dst, H)``.

        Returns:
            The updated target features.

        Raises:
            ValueError: ``edge_index`` or ``r`` has the wrong shape.
        """
        if isinstance(x, torch.Tensor):
            x_src = x_dst = self.attn_prenorm_x_src(x)
        else:
            x_src = self.attn_prenorm_x_src(x[0])
            x_dst = self.attn_prenorm_x_dst(x[1])
            x = x[1]
        if edge_index.dim() != 2 or edge_index.size(0) != 2:
            raise ValueError(f"edge_index must have shape (2, E), got {tuple(edge_index.shape)}")
        if r is not None and r.size(0) != edge_index.size(1):
            raise ValueError(
                f"r must have shape ({edge_index.size(1)}, H) to match edge_index, got {tuple(r.shape)}"
            )
        if self.has_pos_emb and r is not None:
            r = self.attn_prenorm_r(r)
        x = x + self.attn_postnorm(self._attn_block(x_src, x_dst, r, edge_index))
        return x + self.ff_postnorm(self.ff_mlp(self.ff_prenorm(x)))

    def _attn_block(
        self,
        x_src: torch.Tensor,
        x_dst: torch.Tensor,
        r: torch.Tensor | None,
        edge_index: torch.Tensor,
    ) -> torch.Tensor:
        def heads(t: torch.Tensor) -> torch.Tensor:
            return rearrange(t, "n (h d) -> n h d", h=self.num_heads)

        src, dst = edge_index[0], edge_index[1]
        q_i = heads(self.to_q(x_dst))[dst]
        k_j = heads(self.to_k(x_src))[src]
        v_j = heads(self.to_v(x_src))[src]
        if self.has_pos_emb and r is not None:
            k_j = k_j + heads(self.to_k_r(r))
            v_j = v_j + heads(self.to_v_r(r))
        sim = (q_i * k_j).sum(dim=-1) * self.scale  # (E, heads)
        attn = self.attn_drop(scatter_softmax(sim, dst, dim=0, dim_size=x_dst.size(0)))
        messages = v_j * rearrange(attn, "e h -> e h 1")
        agg = rearrange(scatter_sum(messages, dst, dim=0, dim_size=x_dst.size(0)), "n h d -> n (h d)")
        gate = torch.sigmoid(self.to_g(torch.cat([agg, x_dst], dim=-1)))
        return self.to_out(agg + gate * (self.to_s(x_dst) - agg))
