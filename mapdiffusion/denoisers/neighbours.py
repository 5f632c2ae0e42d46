"""Neighbour geometry: each point reads the points of *other* elements nearest to it, in its own frame.

A per-element offset is invisible to anything that looks at one element, or at pooled element
features in absolute coordinates: a divider 0.6 m too far left looks like any other divider. It
shows only against the neighbours: the centerline it should run parallel to at half a lane width,
the lane segment whose end it should meet. This layer gives every point that view.

For point ``i`` (position ``x_i``, unit tangent ``u_i`` along its element, normal ``n_i``) and each of
its ``k`` nearest points ``j`` on other valid elements, the edge descriptor is

    ``g_ij = [<x_j - x_i, u_i> / s, <x_j - x_i, n_i> / s, ||x_j - x_i|| / s, <u_j, u_i>, <u_j, n_i>,
    start_j, end_j]``

with ``s`` the ``scale`` (latent units), ``start_j`` / ``end_j`` 1 where ``j`` is the first / last valid
point of its element, plus an embedding of ``j``'s element class. With ``ends > 0`` every point
also reads the ``ends`` nearest *endpoints* of other elements, wherever they are among the points:
the lane graph joins elements end to start, and an element cut short by the mapper ends metres
before the segment it should meet, further away than the parallel elements beside it. Point ``i`` attends
over its edges with its own feature as the query (vector attention, see :class:`NeighbourGeometry`).
The descriptor is invariant to rotating and translating the scene and the attention is equivariant to permuting the elements, as the unordered axis requires.

Context polylines (the tracks of the agents observed in the scene, say) can join the candidates:
they are read, never refined, and they carry what no map element can, an absolute anchor. A
vehicle's track lies near its lane's centerline.

Positions are the first two latent dims, so the layer is meaningful for Cartesian latents (the
``cartesian`` codec); its relative offsets are in latent units.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

EDGE_DIM = 7


def tangents(pos: torch.Tensor, point_mask: torch.Tensor) -> torch.Tensor:
    """Unit tangents along each element: central differences, one-sided at ends and masked gaps.

    Shapes:
        pos ``(B, N, P, 2)``, point_mask ``(B, N, P)`` → ``(B, N, P, 2)`` (``(1, 0)`` where undefined).
    """
    valid = point_mask[..., None]
    prev = torch.cat([pos[:, :, :1], pos[:, :, :-1]], dim=2)
    prev_ok = torch.cat([valid[:, :, :1], valid[:, :, :-1]], dim=2)
    nxt = torch.cat([pos[:, :, 1:], pos[:, :, -1:]], dim=2)
    nxt_ok = torch.cat([valid[:, :, 1:], valid[:, :, -1:]], dim=2)
    d = torch.where(nxt_ok, nxt, pos) - torch.where(prev_ok, prev, pos)
    norm = d.norm(dim=-1, keepdim=True)
    fallback = torch.tensor([1.0, 0.0], dtype=pos.dtype, device=pos.device)
    return torch.where(norm > 1e-9, d / norm.clamp(min=1e-9), fallback)


def element_ends(point_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether each point is the first / the last valid point of its element.

    Shapes:
        point_mask ``(B, N, P)`` → two ``(B, N, P)`` bool.
    """
    count = point_mask.long().cumsum(-1)
    first = point_mask & (count == 1)
    last = point_mask & (count == count[..., -1:])
    return first, last


@torch.no_grad()
def nearest_other(
    pos: torch.Tensor,
    point_mask: torch.Tensor,
    k: int,
    context: torch.Tensor | None = None,
    context_mask: torch.Tensor | None = None,
    ends: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest valid points of other elements (and of the context polylines) for every point,
    then its ``ends`` nearest endpoints of other elements (first or last valid points; never context).

    Shapes:
        pos ``(B, N, P, 2)``, point_mask ``(B, N, P)``, context ``(B, M, S, 2)``, context_mask
        ``(B, M, S)`` → index ``(B, N·P, k')`` into the flattened points (the context's after the
        map's) and its validity ``(B, N·P, k')``, ``k' = min(k, N·P + M·S) + min(ends, N·P)``.
    """
    b, n, p, _ = pos.shape
    flat = rearrange(pos, "b n p d -> b (n p) d").float()
    valid = rearrange(point_mask, "b n p -> b (n p)")
    element = torch.arange(n, device=pos.device).repeat_interleave(p)
    keys, key_valid, key_element = flat, valid, element
    if context is not None:
        m, s = context.shape[1:3]
        keys = torch.cat([flat, rearrange(context, "b m s d -> b (m s) d").float()], dim=1)
        key_valid = torch.cat([valid, rearrange(context_mask, "b m s -> b (m s)")], dim=1)
        key_element = torch.cat([element, torch.full((m * s,), -1, device=pos.device)])
    dist = torch.cdist(flat, keys)
    blocked = (element[:, None] == key_element[None, :])[None] | ~key_valid[:, None, :]
    dist = dist.masked_fill(blocked, float("inf"))
    d, index = dist.topk(min(k, keys.shape[1]), dim=-1, largest=False)
    if ends:
        first, last = element_ends(point_mask)
        endpoint = rearrange(first | last, "b n p -> b (n p)")
        not_end = torch.ones_like(key_valid)
        not_end[:, : n * p] = ~endpoint
        d_end, index_end = dist.masked_fill(not_end[:, None, :], float("inf")).topk(
            min(ends, n * p), dim=-1, largest=False
        )
        d, index = torch.cat([d, d_end], dim=-1), torch.cat([index, index_end], dim=-1)
    return index, torch.isfinite(d) & valid[..., None]


def _moving(context: torch.Tensor, context_mask: torch.Tensor) -> torch.Tensor:
    """Whether each context point moved from its previous valid step (else its tangent is noise)."""
    step = (context[:, :, 1:] - context[:, :, :-1]).norm(dim=-1)
    ok = context_mask[:, :, 1:] & context_mask[:, :, :-1]
    moved = (step > 1e-4) & ok
    return torch.cat([moved[:, :, :1], moved], dim=2) & context_mask


class NeighbourGeometry(nn.Module):
    """The relative geometry of each point's nearest points on other elements (see the module doc).

    Lightweight vector attention, cheap enough for every point of every element: with ``w`` the edge
    width, ``z_ij = GELU(W_g g_ij + E(class_j) + W_q h_i)``, logits ``W_a z_ij`` (one per head) and
    values ``W_v z_ij``; the heads' softmax-weighted sums are projected back to ``dim``.

    Args:
        dim: point feature width.
        num_heads: attention heads (``width`` must be divisible by it).
        k: neighbours per point.
        ends: nearest endpoints of other elements per point, on top of the ``k`` neighbours.
        scale: length (latent units) that maps to 1 in the descriptor.
        num_classes: element classes embedded for the neighbour (0: none).
        width: edge feature width ``w``.
        context: also read context polylines (agent tracks): their points join the candidates
            with a learned "context" embedding in place of a class, and the tangent features of a
            standing context point are zero.

    Shapes:
        ``edges(pos (B, N, P, 2), point_mask (B, N, P), element_class (B, N) | None, context
        (B, M, S, 2) | None, context_mask (B, M, S) | None)`` → an opaque tuple;
        ``forward(h (B, N, P, dim), edges)`` → ``(B, N, P, dim)``, zero for a point with no
        neighbour.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        k: int,
        scale: float,
        num_classes: int = 0,
        width: int = 32,
        context: bool = False,
        ends: int = 0,
    ) -> None:
        super().__init__()
        if width % num_heads:
            raise ValueError(f"width={width} must be divisible by num_heads={num_heads}")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if not scale > 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        if ends < 0:
            raise ValueError(f"ends must be >= 0, got {ends}")
        self.k, self.ends, self.scale, self.num_heads = k, ends, float(scale), num_heads
        self.geo = nn.Linear(EDGE_DIM, width)
        self.class_emb = nn.Embedding(num_classes, width) if num_classes else None
        self.context_emb = nn.Parameter(torch.randn(width) * 0.02) if context else None
        self.q = nn.Linear(dim, width)
        self.logits = nn.Linear(width, num_heads)
        self.values = nn.Linear(width, width)
        self.out = nn.Linear(width, dim)

    def edges(
        self,
        pos: torch.Tensor,
        point_mask: torch.Tensor,
        element_class: torch.Tensor | None,
        context: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
    ):
        b, n, p, _ = pos.shape
        if context is not None and self.context_emb is None:
            raise ValueError("context was given but this layer was built with context=False")
        index, ok = nearest_other(pos, point_mask, self.k, context, context_mask, self.ends)
        rows = torch.arange(b, device=pos.device)[:, None, None]
        tan = rearrange(tangents(pos, point_mask), "b n p d -> b (n p) d")
        flat = rearrange(pos, "b n p d -> b (n p) d")
        key_ends = rearrange(torch.stack(element_ends(point_mask), dim=-1), "b n p two -> b (n p) two")
        keys, key_tan = flat, tan
        if context is not None:
            # a standing agent has no direction: its tangent features are zero
            ctan = tangents(context, context_mask) * _moving(context, context_mask)[..., None]
            keys = torch.cat([flat, rearrange(context, "b m s d -> b (m s) d")], dim=1)
            key_tan = torch.cat([tan, rearrange(ctan, "b m s d -> b (m s) d")], dim=1)
            key_ends = torch.cat(
                [key_ends, key_ends.new_zeros(b, context.shape[1] * context.shape[2], 2)], dim=1
            )
        rel = keys[rows, index] - flat[:, :, None]
        u = tan[:, :, None]
        nrm = torch.stack([-u[..., 1], u[..., 0]], dim=-1)
        tan_j = key_tan[rows, index]
        geo = torch.stack(
            [
                (rel * u).sum(-1) / self.scale,
                (rel * nrm).sum(-1) / self.scale,
                rel.norm(dim=-1) / self.scale,
                (tan_j * u).sum(-1),
                (tan_j * nrm).sum(-1),
            ],
            dim=-1,
        )
        geo = torch.cat([geo, key_ends[rows, index].to(geo.dtype)], dim=-1)
        e = self.geo(geo)
        if self.class_emb is not None and element_class is not None:
            cls = rearrange(element_class, "b n -> b n 1").expand(-1, -1, p).reshape(b, n * p)
            from_map = index < n * p
            e = e + self.class_emb(cls[rows, index.clamp(max=n * p - 1)]) * from_map[..., None].to(e.dtype)
        if context is not None:
            e = e + self.context_emb * (index >= n * p)[..., None].to(e.dtype)
        return e, ok

    def forward(self, h: torch.Tensor, edges) -> torch.Tensor:
        e, ok = edges
        n = h.shape[1]
        z = F.gelu(e + rearrange(self.q(h), "b n p w -> b (n p) 1 w"))
        logits = self.logits(z).masked_fill(~ok[..., None], float("-inf"))
        any_ok = ok.any(-1)
        weights = torch.softmax(logits.masked_fill(~any_ok[..., None, None], 0.0), dim=2)
        values = rearrange(self.values(z), "b l k (h c) -> b l k h c", h=self.num_heads)
        pooled = rearrange((weights[..., None] * values).sum(2), "b l h c -> b l (h c)")
        out = self.out(pooled) * any_ok[..., None].to(h.dtype)
        return rearrange(out, "b (n p) c -> b n p c", n=n)
