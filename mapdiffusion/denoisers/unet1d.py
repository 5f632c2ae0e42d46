"""1-D U-Net core: FiLM-conditioned residual convolutions along the ordered points of each element."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from mapdiffusion.denoisers.base import Denoiser, DenoiserConfig
from mapdiffusion.denoisers.layers import ElementContext, TimestepEmbedder, masked_mean, valid_reach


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
        x ``(G, C_in, L)``, mask ``(G, 1, L)``, film ``(G, E)`` → ``(G, C_out, L)``; or packed rows
        (:class:`PackedRows`): x ``(1, C_in, T)``, mask ``(1, 1, T)``, film ``(G, E)`` and ``rows``
        ``(T,)``, the row of each sample.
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

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, film: torch.Tensor, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)) * mask)
        if rows is None:
            scale, shift = rearrange(self.film(film), "g (two c) -> two g c 1", two=2)
        else:  # packed rows (1, C, T): each sample takes its row's FiLM vector
            scale, shift = rearrange(self.film(film)[rows], "t (two c) -> two 1 c t", two=2)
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
        length = p + (-p) % mult
        rows = F.pad(rearrange(x, "b n p d -> (b n) d p"), (0, length - p))
        masks = F.pad(rearrange(point_mask, "b n p -> (b n) 1 p"), (0, length - p)).to(x.dtype)
        packed = PackedRows.of(masks[:, 0] > 0, mult)
        if packed is not None:  # mostly padded (a whole QCNet map): the rows end to end
            rows, masks = packed.pack(rows), packed.pack(masks)
        near = None
        if self.neighbours is not None:
            edges = self.neighbours.edges(x[..., :2], point_mask, element_class, *(context or ()))

            def near(first: torch.Tensor) -> torch.Tensor:
                full = first if packed is None else packed.unpack(first, length)
                h = self.neighbours(rearrange(full[..., :p], "(b n) c p -> b n p c", b=b), edges)
                h = F.pad(rearrange(h, "b n p c -> (b n) c p"), (0, length - p))
                return h if packed is None else packed.pack(h)

        out = self._run(rows, masks, packed, t, element_mask, cond, cond_mask, element_class, near)
        if packed is not None:
            out = packed.unpack(out, length)
        return rearrange(out[..., :p], "(b n) d p -> b n p d", b=b)

    def _forward_valid(
        self, values, slot, t, element_mask, point_mask, cond, cond_mask, element_class, context
    ):
        """The valid points packed end to end straight from ``values``: no padded map is built
        (where ``_forward`` would pack them too; a dense map takes the padded forward)."""
        if self.neighbours is not None or torch.compiler.is_compiling():
            return super()._forward_valid(
                values, slot, t, element_mask, point_mask, cond, cond_mask, element_class, context
            )
        b, n, p = point_mask.shape
        mult = 2**self.levels
        length = p + (-p) % mult
        packed = PackedRows.of(F.pad(point_mask.reshape(b * n, p), (0, length - p)), mult)
        if packed is None:  # a dense map: the padded forward, as ``_forward`` runs it (same numbers)
            return super()._forward_valid(
                values, slot, t, element_mask, point_mask, cond, cond_mask, element_class, context
            )
        pos = packed.start[slot // p] + slot % p
        rows = values.new_zeros(values.size(1), packed.total)
        rows[:, pos] = values.T
        masks = values.new_zeros(packed.total)
        masks[pos] = 1.0
        out = self._run(
            rows[None], masks[None, None], packed, t, element_mask, cond, cond_mask, element_class
        )
        return out[0][:, pos].T

    def _run(self, rows, masks, packed, t, element_mask, cond, cond_mask, element_class, near=None):
        """The network on ``(G, D, L)`` rows with masks ``(G, 1, L)``, or on ``packed`` ones
        ``(1, D, T)``; ``near`` adds the neighbour features to the first ones."""
        b = element_mask.size(0)
        first = self.inp(rows) * masks
        if near is not None:
            first = first + near(first) * masks
        if packed is None:
            elem = masked_mean(rearrange(first, "g c l -> g l c"), masks[:, 0] > 0, dim=1)
        else:
            elem = packed.row_mean(first, masks)
        elem = rearrange(self.elem_proj(elem), "(b n) c -> b n c", b=b)
        if self.class_emb is not None and element_class is not None:
            elem = elem + self.class_emb(element_class)
        ctx = self.context(elem, element_mask, cond, cond_mask)
        film = F.silu(rearrange(self.time(t)[:, None] + ctx, "b n c -> (b n) c"))
        return self._levels(first, masks, film, packed)

    def _levels(
        self, h: torch.Tensor, m: torch.Tensor, film: torch.Tensor, packed: PackedRows | None = None
    ) -> torch.Tensor:
        """The residual levels and the output layer on ``(G, C, L)`` features with mask ``(G, 1, L)``
        (or on ``packed`` rows: ``(1, C, T)``, with each sample's row for the FiLM vectors)."""
        skips, masks = [], [m]
        rows = [None if packed is None else packed.sample_row]
        for lvl, blocks in enumerate(self.down):
            for block in blocks:
                h = block(h, masks[-1], film, rows[-1])
            if lvl < self.levels:
                skips.append(h)
                h = self.downsample[lvl](h)
                masks.append(F.max_pool1d(masks[-1], 2))
                rows.append(None if packed is None else rows[-1][::2])
                h = h * masks[-1]
        for blocks in self.up:
            masks.pop()
            rows.pop()
            h = F.interpolate(h, scale_factor=2, mode="nearest")
            h = torch.cat([h, skips.pop()], dim=1) * masks[-1]
            for block in blocks:
                h = block(h, masks[-1], film, rows[-1])
        return self.out(F.silu(self.out_norm(h)) * m)


PACK_FILL = 0.5
"""Rows are packed end to end when their cut lengths (and gaps) fill less than this share of the
padded ``(G, L)`` layout; denser maps (bench-map's patches) keep the padded layout, with no copy."""


class PackedRows:
    """Rows of a ``(G, C, L)`` layout cut to their valid points and laid end to end in ``(1, C, T)``.

    Every convolution input of the U-Net is zero beyond a row's last valid point, so a row cut to
    any length that covers its valid points and is a multiple of ``multiple`` (``2**levels``) gives
    the same output there. Each row is cut so, starts at a multiple of ``multiple`` and is followed
    by ``multiple`` zero samples: at every level the gap holds at least one masked sample, which
    is all a 3-tap convolution reaches, and the stride-2 samplings see each row as they would alone.
    A whole QCNet map (every polygon padded to the longest, a few percent of its slots filled) then
    costs what its points cost, in one pass of every layer. Rows without a valid point take no
    samples.

    Shapes:
        valid: ``(G, L)`` bool. ``pack``: ``(G, C, L)`` → ``(1, C, T)``; ``unpack`` the reverse
        (zero outside the cut rows); ``sample_row``: ``(T,)``, the row each sample belongs to;
        ``start``: ``(G,)``, where each row begins.
    """

    def __init__(self, valid: torch.Tensor, multiple: int) -> None:
        g, full = valid.shape
        device = valid.device
        reach = valid_reach(valid)
        cut = (reach + multiple - 1) // multiple * multiple
        span = torch.where(cut > 0, cut + multiple, 0)
        start = torch.cumsum(span, 0) - span
        self.rows = torch.repeat_interleave(torch.arange(g, device=device), cut)
        first = torch.repeat_interleave(torch.cumsum(cut, 0) - cut, cut)
        self.cols = torch.arange(self.rows.numel(), device=device) - first
        self.start = start
        self.pos = start[self.rows] + self.cols
        self.total = int(span.sum())
        self.sample_row = torch.repeat_interleave(torch.arange(g, device=device), span)
        self.num_rows = g

    @classmethod
    def of(cls, valid: torch.Tensor, multiple: int) -> PackedRows | None:
        """The packing of ``valid``, or None where it would not save work (or while traced)."""
        if torch.compiler.is_compiling() or valid.numel() == 0:
            return None
        packed = cls(valid, multiple)
        return packed if 0 < packed.total < PACK_FILL * valid.numel() else None

    def pack(self, x: torch.Tensor) -> torch.Tensor:
        out = x.new_zeros(x.size(1), self.total)
        out[:, self.pos] = x[self.rows, :, self.cols].T
        return out[None]

    def unpack(self, y: torch.Tensor, length: int) -> torch.Tensor:
        out = y.new_zeros(self.num_rows, y.size(1), length)
        out[self.rows, :, self.cols] = y[0][:, self.pos].T
        return out

    def row_mean(self, h: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Each row's mean of ``h`` over its valid samples (0 for a row with none): ``(G, C)``."""
        w = mask[0, 0]
        sums = h.new_zeros(self.num_rows, h.size(1)).index_add_(0, self.sample_row, (h[0] * w).T)
        count = w.new_zeros(self.num_rows).index_add_(0, self.sample_row, w)
        return sums / count.clamp(min=1)[:, None]
