"""1-D U-Net core: FiLM-conditioned residual convolutions along the ordered points of each element."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from mapdiffusion.denoisers.base import Denoiser, DenoiserConfig
from mapdiffusion.denoisers.layers import ElementContext, TimestepEmbedder, masked_mean


class ChannelNorm(nn.Module):
    """LayerNorm over channels at each point of ``(G, C, L)``: no statistics cross points or elements."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return rearrange(self.norm(rearrange(x, "g c l -> g l c")), "g l c -> g c l")


class FiLMResBlock(nn.Module):
    """Two masked 3-tap convolutions with a FiLM (scale, shift) from the conditioning vector.

    Shapes:
        x ``(G, C_in, L)``, mask ``(G, 1, L)``, film ``(G, E)`` → ``(G, C_out, L)``.
    """

    def __init__(self, in_channels: int, out_channels: int, film_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm1 = ChannelNorm(in_channels)
        self.conv1 = nn.Conv1d(in_channels, out_channels, 3, padding=1)
        self.film = nn.Linear(film_dim, 2 * out_channels)
        self.norm2 = ChannelNorm(out_channels)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = nn.Conv1d(out_channels, out_channels, 3, padding=1)
        self.skip = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, mask: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)) * mask)
        scale, shift = rearrange(self.film(film), "g (two c) -> two g c 1", two=2)
        h = h * (1 + scale) + shift
        h = self.conv2(self.dropout(F.silu(self.norm2(h))) * mask)
        return (self.skip(x) + h) * mask


class UNet1DDenoiser(Denoiser):
    """A 1-D U-Net along the P ordered points of every element (Diffusion Policy style).

    Each element is a sequence of P points. Its FiLM vector is the step embedding plus a scene
    context: element embeddings (masked means of the first features) pass through masked
    self-attention across elements — and cross-attention to condition tokens, when given — so the
    context is permutation-equivariant over elements. With ``DenoiserConfig.neighbours`` the first
    features also read the geometry of each point's nearest points on other elements. Any
    ``P >= 2`` works: the sequence is padded (with masked points) to a multiple of ``2**levels``
    inside and cropped back.
    """

    def __init__(self, config: DenoiserConfig) -> None:
        super().__init__(config)
        c = config.hidden_dim
        widths = [c * m for m in config.channel_mult]
        self.levels = len(widths) - 1
        self.time = TimestepEmbedder(c)
        self.class_emb = nn.Embedding(config.num_classes, c) if config.num_classes else None
        self.inp = nn.Conv1d(config.latent_dim, widths[0], 3, padding=1)
        self.neighbours = self._neighbour_layer(widths[0])
        self.elem_proj = nn.Linear(widths[0], c)
        self.context = ElementContext(c, config.num_heads, config.cond_dim)
        blk = lambda i, o: FiLMResBlock(i, o, c, config.dropout)  # noqa: E731
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        for lvl in range(len(widths)):
            w_in = widths[max(lvl - 1, 0)]
            self.down.append(
                nn.ModuleList(
                    [blk(w_in if j == 0 else widths[lvl], widths[lvl]) for j in range(config.depth)]
                )
            )
            if lvl < self.levels:
                self.downsample.append(nn.Conv1d(widths[lvl], widths[lvl], 3, stride=2, padding=1))
        self.up = nn.ModuleList()
        for lvl in reversed(range(self.levels)):
            self.up.append(
                nn.ModuleList(
                    [
                        blk(widths[lvl + 1] + widths[lvl] if j == 0 else widths[lvl], widths[lvl])
                        for j in range(config.depth)
                    ]
                )
            )
        self.out_norm = ChannelNorm(widths[0])
        self.out = nn.Conv1d(widths[0], config.latent_dim, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def _forward(self, x, t, element_mask, point_mask, cond, cond_mask, element_class, context=None):
        b, n, p, _ = x.shape
        mult = 2**self.levels
        pad = (-p) % mult
        h = F.pad(rearrange(x, "b n p d -> (b n) d p"), (0, pad))
        m = F.pad(rearrange(point_mask, "b n p -> (b n) 1 p"), (0, pad)).to(x.dtype)

        h = self.inp(h) * m
        if self.neighbours is not None:
            edges = self.neighbours.edges(x[..., :2], point_mask, element_class, *(context or ()))
            near = self.neighbours(rearrange(h[..., :p], "(b n) c p -> b n p c", b=b), edges)
            h = h + F.pad(rearrange(near, "b n p c -> (b n) c p"), (0, pad)) * m
        elem = self.elem_proj(masked_mean(rearrange(h, "g c l -> g l c"), m[:, 0] > 0, dim=1))
        elem = rearrange(elem, "(b n) c -> b n c", b=b)
        if self.class_emb is not None and element_class is not None:
            elem = elem + self.class_emb(element_class)
        ctx = self.context(elem, element_mask, cond, cond_mask)
        film = F.silu(rearrange(self.time(t)[:, None] + ctx, "b n c -> (b n) c"))

        skips, masks = [], [m]
        for lvl, blocks in enumerate(self.down):
            for block in blocks:
                h = block(h, masks[-1], film)
            if lvl < self.levels:
                skips.append(h)
                h = self.downsample[lvl](h)
                masks.append(F.max_pool1d(masks[-1], 2))
                h = h * masks[-1]
        for blocks in self.up:
            masks.pop()
            h = F.interpolate(h, scale_factor=2, mode="nearest")
            h = torch.cat([h, skips.pop()], dim=1) * masks[-1]
            for block in blocks:
                h = block(h, masks[-1], film)
        h = self.out(F.silu(self.out_norm(h)) * m)[..., :p]
        return rearrange(h, "(b n) d p -> b n p d", b=b)
