"""Transformer core: attention along the points of each element and across elements, adaLN-Zero."""

from __future__ import annotations

import torch
from einops import rearrange
from torch import nn

from mapdiffusion.denoisers.base import Denoiser, DenoiserConfig
from mapdiffusion.denoisers.layers import (
    MaskedAttention,
    TimestepEmbedder,
    masked_mean,
    sinusoidal_embedding,
    valid_reach,
)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


BUCKET_MIN_ROWS = 32
"""Rows per bucket at least: with fewer, the extra passes through the layers cost more than the
padding they skip (bench batches of 32 scenes stay in one pass)."""
BUCKET_MAX = 4
"""Buckets at most."""
BUCKET_SAVING = 0.15
"""Rows are bucketed only when that cuts the padded tokens by at least this share."""


def row_buckets(element_mask: torch.Tensor, point_mask: torch.Tensor) -> list[tuple] | None:
    """Rows grouped by how far their valid elements and points reach, each group cut to its own reach.

    Every step of the Transformer reads only its own row (scene), and a row's elements beyond its
    last valid one (points beyond its last valid point) are masked everywhere, so a group of rows
    cut to ``(n_k, p_k)`` gives the same output on what it keeps. A whole QCNet map's pl2pl sets
    (224 polygons, 63–216 edges each, padded to 216) then attend over 69 % of the padded keys'
    work. Rows are sorted by their own padded size and split into up to :data:`BUCKET_MAX` groups
    of equal count.

    Returns:
        ``[(rows, n_k, p_k), ...]`` (``rows`` a ``(b_k,)`` index tensor; rows with no valid
        point are in none), or None where one padded pass is as good: under tracing, fewer than
        ``2 · BUCKET_MIN_ROWS`` rows, no valid point, or less than :data:`BUCKET_SAVING` saved.

    Shapes:
        element_mask ``(B, N)``, point_mask ``(B, N, P)``.
    """
    if torch.compiler.is_compiling() or torch.jit.is_tracing():
        return None  # the grouping depends on the data: traced programs stay padded
    b, n, p = point_mask.shape
    count = min(BUCKET_MAX, b // BUCKET_MIN_ROWS)
    if count < 2:
        return None
    valid = point_mask & element_mask[..., None]
    n_reach, p_reach = valid_reach(valid.any(2)), valid_reach(valid.any(1))
    size = n_reach * p_reach
    order = torch.argsort(size, stable=True)
    order = order[size[order] > 0]  # rows with no valid point take no pass (their output is masked)
    if order.numel() == 0:
        return None
    groups = []
    for rows in torch.tensor_split(order, min(count, order.numel())):
        groups.append((rows, int(n_reach[rows].max()), int(p_reach[rows].max())))
    tokens = sum(len(rows) * n_k * p_k for rows, n_k, p_k in groups)
    if tokens > (1 - BUCKET_SAVING) * b * n * p:
        return None
    return groups


class MapBlock(nn.Module):
    """One block: point attention within each element, element attention across the scene,
    optional cross-attention to condition tokens, and an MLP — each sub-layer gated by adaLN-Zero.

    The element step pools each element's points (masked mean), attends across elements with the
    element mask and no positional encoding (permutation-equivariant), and broadcasts the result
    back to the element's points. Condition tokens are read by the element tokens the same way.

    With ``inducing = m > 0`` the element step goes through ``m`` learned tokens instead
    (ISAB, Lee et al. 2019): they read the valid elements, then every element reads them; the
    output still does not depend on the elements' order, at ``2·N·m`` instead of ``N²``.

    Shapes:
        x ``(B, N, P, H)``, c ``(B, H)`` step embedding → ``(B, N, P, H)``.
    """

    def __init__(self, dim: int, num_heads: int, cond_dim: int, dropout: float, inducing: int = 0) -> None:
        super().__init__()
        self.inducing = nn.Parameter(torch.randn(inducing, dim) * dim**-0.5) if inducing else None
        self.induced_attn = MaskedAttention(dim, num_heads) if inducing else None
        self.has_cond = cond_dim > 0
        n_sub = 4 if self.has_cond else 3
        self.norms = nn.ModuleList([nn.LayerNorm(dim, elementwise_affine=False) for _ in range(n_sub)])
        self.point_attn = MaskedAttention(dim, num_heads)
        self.elem_attn = MaskedAttention(dim, num_heads)
        self.cross_attn = MaskedAttention(dim, num_heads, kv_dim=cond_dim) if self.has_cond else None
        self.mlp = nn.Sequential(
            nn.Linear(dim, 4 * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(4 * dim, dim)
        )
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * n_sub * dim))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(self, x, c, element_mask, point_mask, cond, cond_mask):
        b, n, p, _ = x.shape
        mods = rearrange(self.ada(c), "b (k three h) -> k three b 1 1 h", three=3, k=len(self.norms))
        # along the ordered points of each element
        shift, scale, gate = mods[0]
        h = rearrange(_modulate(self.norms[0](x), shift, scale), "b n p h -> (b n) p h")
        pm = rearrange(point_mask, "b n p -> (b n) p")
        x = x + gate * rearrange(self.point_attn(h, h, pm), "(b n) p h -> b n p h", b=b)
        # across the unordered elements of the scene
        shift, scale, gate = mods[1]
        e = masked_mean(_modulate(self.norms[1](x), shift, scale), point_mask, dim=2)
        x = x + gate * self._across(e, element_mask)[:, :, None]
        if self.cross_attn is not None:
            shift, scale, gate = mods[3]
            e = masked_mean(_modulate(self.norms[3](x), shift, scale), point_mask, dim=2)
            if cond is not None:
                x = x + gate * self.cross_attn(e, cond, cond_mask)[:, :, None]
        shift, scale, gate = mods[2]
        return x + gate * self.mlp(_modulate(self.norms[2](x), shift, scale))

    def _across(self, e: torch.Tensor, element_mask: torch.Tensor) -> torch.Tensor:
        """Element tokens ``(B, N, H)`` attend across the scene: over every element, or through
        the inducing tokens."""
        if self.inducing is None:
            return self.elem_attn(e, e, element_mask)
        b = e.size(0)
        tokens = self.induced_attn(self.inducing.to(e.dtype).expand(b, -1, -1), e, element_mask)
        return self.elem_attn(e, tokens, element_mask.new_ones(b, tokens.size(1)))  # padded rows masked later


class TransformerDenoiser(Denoiser):
    """Factorised map Transformer (DiT-style conditioning on the step, adaLN-Zero).

    Point tokens get a sinusoidal encoding of their index along the element (the only ordered
    axis) and, when configured, an embedding of the element class and the geometry of their
    nearest points on other elements (``DenoiserConfig.neighbours``). Every gate and the output layer
    start at zero, so a freshly built refiner returns its input exactly.
    """

    def __init__(self, config: DenoiserConfig) -> None:
        super().__init__(config)
        h = config.hidden_dim
        self.inp = nn.Linear(config.latent_dim, h)
        self.time = TimestepEmbedder(h)
        self.class_emb = nn.Embedding(config.num_classes, h) if config.num_classes else None
        self.neighbours = self._neighbour_layer(h)
        self.blocks = nn.ModuleList(
            [
                MapBlock(h, config.num_heads, config.cond_dim, config.dropout, config.set_inducing)
                for _ in range(config.depth)
            ]
        )
        self.out_norm = nn.LayerNorm(h, elementwise_affine=False)
        self.out_ada = nn.Sequential(nn.SiLU(), nn.Linear(h, 2 * h))
        self.out = nn.Linear(h, config.latent_dim)
        for layer in (self.out_ada[1], self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def _forward(self, x, t, element_mask, point_mask, cond, cond_mask, element_class, context=None):
        groups = row_buckets(element_mask, point_mask)
        if groups is None:
            return self._forward_padded(
                x, t, element_mask, point_mask, cond, cond_mask, element_class, context
            )
        out = torch.zeros_like(x)
        for rows, n_k, p_k in groups:
            out[rows, :n_k, :p_k] = self._forward_padded(
                x[rows, :n_k, :p_k],
                t[rows],
                element_mask[rows, :n_k],
                point_mask[rows, :n_k, :p_k],
                None if cond is None else cond[rows],
                None if cond_mask is None else cond_mask[rows],
                None if element_class is None else element_class[rows, :n_k],
                None if context is None else tuple(c[rows] for c in context),
            )
        return out

    def _forward_padded(self, x, t, element_mask, point_mask, cond, cond_mask, element_class, context=None):
        b, n, p, _ = x.shape
        h = self.inp(x) + sinusoidal_embedding(torch.arange(p, device=x.device), self.config.hidden_dim).to(
            x.dtype
        )
        if self.class_emb is not None and element_class is not None:
            h = h + self.class_emb(element_class)[:, :, None]
        if self.neighbours is not None:
            edges = self.neighbours.edges(x[..., :2], point_mask, element_class, *(context or ()))
            h = h + self.neighbours(h, edges)
        c = self.time(t)
        for block in self.blocks:
            h = block(h, c, element_mask, point_mask, cond, cond_mask)
            h = h * point_mask[..., None].to(h.dtype)
        shift, scale = rearrange(self.out_ada(c), "b (two h) -> two b 1 1 h", two=2)
        return self.out(_modulate(self.out_norm(h), shift, scale))
