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
        length = p + (-p) % mult
        rows = F.pad(rearrange(x, "b n p d -> (b n) d p"), (0, length - p))
        masks = F.pad(rearrange(point_mask, "b n p -> (b n) 1 p"), (0, length - p)).to(x.dtype)
        groups = length_buckets(masks[:, 0] > 0, mult)

        # the first features of each group, cropped to its length (rows are independent here)
        first = [self.inp(rows[idx, :, :size]) * masks[idx, :, :size] for idx, size in groups]
        if self.neighbours is not None:
            edges = self.neighbours.edges(x[..., :2], point_mask, element_class, *(context or ()))
            full = _uncrop(first, groups, rows.size(0), length)
            near = self.neighbours(rearrange(full[..., :p], "(b n) c p -> b n p c", b=b), edges)
            near = F.pad(rearrange(near, "b n p c -> (b n) c p"), (0, length - p))
            first = [h + near[idx, :, :size] * masks[idx, :, :size] for h, (idx, size) in zip(first, groups)]
        elem = x.new_zeros(rows.size(0), first[0].size(1))
        for h, (idx, size) in zip(first, groups):
            elem[idx] = masked_mean(rearrange(h, "g c l -> g l c"), masks[idx, 0, :size] > 0, dim=1)
        elem = rearrange(self.elem_proj(elem), "(b n) c -> b n c", b=b)
        if self.class_emb is not None and element_class is not None:
            elem = elem + self.class_emb(element_class)
        ctx = self.context(elem, element_mask, cond, cond_mask)
        film = F.silu(rearrange(self.time(t)[:, None] + ctx, "b n c -> (b n) c"))

        out = [self._levels(h, masks[idx, :, :size], film[idx]) for h, (idx, size) in zip(first, groups)]
        return rearrange(_uncrop(out, groups, rows.size(0), length)[..., :p], "(b n) d p -> b n p d", b=b)

    def _levels(self, h: torch.Tensor, m: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """The residual levels and the output layer on ``(G, C, L)`` features with mask ``(G, 1, L)``."""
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
        return self.out(F.silu(self.out_norm(h)) * m)


GROUP_COST = 2048
"""What one more group of rows costs, in padded point slots: every group runs every layer once, a
fixed cost of a few dozen small kernels (measured on 2 CPU cores at hidden 16, where one group costs
about what 2,000 slots do; ``benchmarks/qcnet_cost.py``)."""


def length_buckets(valid: torch.Tensor, multiple: int) -> list[tuple[slice | torch.Tensor, int]]:
    """Rows grouped by how far their valid points reach, each group with the length it is cut to.

    Every convolution input of the U-Net is zero beyond a row's last valid point, so a row cut to
    any length that covers its valid points and is a multiple of ``multiple`` (``2**levels``)
    gives the same output there. Whole-map layouts (QCNet's: every polygon padded to the longest,
    a few percent of the slots filled) then cost what their points cost. Candidate lengths are
    ``multiple`` times powers of two (and the full length); neighbouring ones are merged where
    the slots a merge pads cost less than a group (:data:`GROUP_COST`), exactly, by dynamic
    programming over the few candidates. Rows without a valid point join the shortest group. One
    group spanning every row is returned as ``slice(None)``, with no copy; so is every row, uncut,
    while ``torch.compile`` / ``torch.export`` trace (the groups depend on the data).

    Shapes:
        valid: ``(G, L)`` bool, ``L`` a multiple of ``multiple``. Returns ``[(rows, length), ...]``.
    """
    full = valid.size(1)
    if torch.compiler.is_compiling():
        return [(slice(None), full)]
    reach = (valid * torch.arange(1, full + 1, device=valid.device)).amax(-1)
    sizes, size = [], multiple
    while size < full:
        sizes.append(size)
        size *= 2
    sizes.append(full)
    bucket = torch.bucketize(reach, torch.tensor(sizes, device=valid.device))
    empty = reach == 0  # no valid point: nothing to compute, so they ride with the shortest group
    counts = torch.bincount(bucket[~empty], minlength=len(sizes)).tolist()
    present = [k for k, c in enumerate(counts) if c]
    if not present:
        return [(slice(None), sizes[0])]
    bucket = bucket.masked_fill(empty, present[0])
    # best[i]: the cheapest grouping of the first i present buckets; a group ends at its longest
    best, cut = [0.0], [0]
    for i in range(1, len(present) + 1):
        options = [
            (best[j] + GROUP_COST + sum(counts[k] for k in present[j:i]) * sizes[present[i - 1]], j)
            for j in range(i)
        ]
        cost, j = min(options)
        best.append(cost)
        cut.append(j)
    ends, i = [], len(present)
    while i:
        ends.append((cut[i], i))
        i = cut[i]
    if len(ends) == 1:
        return [(slice(None), sizes[present[-1]])]
    groups = []
    for j, i in reversed(ends):
        lo, hi = present[j], present[i - 1]
        rows = torch.nonzero((bucket >= lo) & (bucket <= hi)).squeeze(1)
        groups.append((rows, sizes[hi]))
    return groups


def _uncrop(parts: list[torch.Tensor], groups: list, rows: int, length: int) -> torch.Tensor:
    """Cropped ``(G_k, C, L_k)`` group outputs back into one zero-padded ``(rows, C, length)``."""
    if len(groups) == 1 and isinstance(groups[0][0], slice):
        return F.pad(parts[0], (0, length - parts[0].size(-1)))
    out = parts[0].new_zeros(rows, parts[0].size(1), length)
    for h, (idx, size) in zip(parts, groups):
        out[idx, :, :size] = h
    return out
