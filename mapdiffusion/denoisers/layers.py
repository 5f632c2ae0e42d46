"""Building blocks shared by the denoiser cores: step embeddings, masked attention, masked pooling."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn


def sinusoidal_embedding(x: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Transformer sinusoids of a real-valued ``x``.

    Shapes:
        x: ``(...)``; returns ``(..., dim)``.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=x.device) / half)
    angles = x.float()[..., None] * freqs
    emb = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb


class TimestepEmbedder(nn.Module):
    """Integer diffusion step ``t`` → ``(B, dim)`` embedding (sinusoids, then a 2-layer MLP)."""

    def __init__(self, dim: int, frequency_dim: int = 128) -> None:
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(sinusoidal_embedding(t, self.frequency_dim).to(self.mlp[0].weight.dtype))


def valid_reach(valid: torch.Tensor) -> torch.Tensor:
    """How far the valid entries of each row reach: 1 + the index of the last True along the last
    dim, 0 where there is none. Shapes: ``(..., L)`` bool → ``(...)`` int."""
    return (valid * torch.arange(1, valid.size(-1) + 1, device=valid.device)).amax(-1)


def masked_mean(x: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Mean of ``x`` over ``dim`` counting only ``mask``-ed entries (0 where none is valid).

    Shapes:
        x: ``(..., L, ..., C)``; mask: ``x.shape[:-1]``.
    """
    w = mask.to(x.dtype)[..., None]
    if x.size(dim) == 1:  # one entry (a set of single vectors): the same numbers, two kernels fewer
        return (x * w).squeeze(dim)
    return (x * w).sum(dim) / w.sum(dim).clamp(min=1)


class MaskedAttention(nn.Module):
    """Multi-head attention with a key mask; queries without any valid key get zeros (not NaN).

    Args:
        dim: query width.
        num_heads: attention heads; ``dim`` must be divisible by it.
        kv_dim: key/value width (cross-attention); defaults to ``dim``.

    Shapes:
        query ``(G, Lq, dim)``, context ``(G, Lk, kv_dim)``, key_mask ``(G, Lk)`` → ``(G, Lq, dim)``.
    """

    def __init__(self, dim: int, num_heads: int, kv_dim: int | None = None) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim={dim} must be divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(kv_dim or dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, query: torch.Tensor, context: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        h = self.num_heads
        any_valid = key_mask.any(-1)
        if context.size(1) == 1:
            return self._one_key(query, context, any_valid)
        q = rearrange(self.q(query), "g l (h c) -> g h l c", h=h)
        k, v = rearrange(self.kv(context), "g l (two h c) -> two g h l c", two=2, h=h)
        safe = key_mask | ~any_valid[:, None]  # a row with no valid key attends to all, then is zeroed
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=safe[:, None, None, :])
        out = self.out(rearrange(out, "g h l c -> g l (h c)"))
        return out * any_valid[:, None, None].to(out.dtype)

    def _one_key(self, query: torch.Tensor, context: torch.Tensor, any_valid: torch.Tensor) -> torch.Tensor:
        """One key (a set of single vectors, QCNet's pl2pl rows): the softmax over it is exactly 1,
        so every query reads its value; the same numbers without a kernel call per row."""
        value = self.kv(context)[..., self.q.out_features :]  # (k, v) halves, as forward splits them
        out = self.out(value).expand(-1, query.size(1), -1)
        if torch.is_grad_enabled():  # keep q in the graph, as the softmax does (its gradient is 0)
            out = out + 0.0 * self.q(query[:, :1]).sum()
        return out * any_valid[:, None, None].to(out.dtype)


class ElementContext(nn.Module):
    """Permutation-equivariant context across the unordered elements of a scene.

    One pre-norm block: masked self-attention over the N elements, optional cross-attention to
    condition tokens, and an MLP. No positional encoding across N, so permuting the elements
    permutes the output.

    Shapes:
        elements ``(B, N, dim)``, element_mask ``(B, N)``, cond ``(B, M, cond_dim)``, cond_mask
        ``(B, M)`` → ``(B, N, dim)``.
    """

    def __init__(self, dim: int, num_heads: int, cond_dim: int = 0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.self_attn = MaskedAttention(dim, num_heads)
        self.cross_attn = MaskedAttention(dim, num_heads, kv_dim=cond_dim) if cond_dim else None
        self.norm2 = nn.LayerNorm(dim) if cond_dim else None
        self.norm3 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(
        self,
        elements: torch.Tensor,
        element_mask: torch.Tensor,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        x = elements
        h = self.norm1(x)
        x = x + self.self_attn(h, h, element_mask)
        if self.cross_attn is not None and cond is not None:
            x = x + self.cross_attn(self.norm2(x), cond, cond_mask)
        x = x + self.mlp(self.norm3(x))
        return x * element_mask[..., None].to(x.dtype)
