"""Flat VectorNet vector rows ↔ padded ``(B, N, P, D)`` maps, exactly, in both directions.

VectorNet (and torch_geometric in general) stores a batch of scenes as flat rows: ``V`` vectors
``(V, D)``, the polyline of every vector ``polyline_index (V,)`` and the scene of every polyline
``polyline_batch (L,)``. mapdiffusion works on padded maps ``(B, N, P, D)`` with masks. A
:class:`VectorLayout` records where every row sits in the padded map:

* scene ``b = polyline_batch[polyline_index[v]]``;
* element ``n`` = rank of the row's polyline among the polylines of its scene, in index order;
* point ``p`` = rank of the row among the rows of its polyline, in row order.

So ``layout.to_rows(layout.to_dense(rows))`` is ``rows`` itself, bit for bit and in the same row
order, whatever the order of the rows or polylines (they need not be sorted or contiguous).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def check_index(name: str, index: object, shape_text: str) -> torch.Tensor:
    """An integer index tensor of rank 1, as ``torch.long``; errors name ``name`` and ``shape_text``."""
    if not isinstance(index, torch.Tensor):
        raise TypeError(
            f"{name} must be an integer torch.Tensor of shape {shape_text}, got {type(index).__name__}"
        )
    if index.is_floating_point() or index.dtype == torch.bool or index.is_complex():
        raise TypeError(f"{name} must be an integer tensor of shape {shape_text}, got dtype {index.dtype}")
    if index.dim() != 1:
        raise ValueError(f"{name} must have shape {shape_text}, got {tuple(index.shape)}")
    return index.long()


def group_slots(group: torch.Tensor, num_groups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rank of every entry among the entries of its group, in position order.

    Args:
        group: group of every entry, values in ``[0, num_groups)``.
        num_groups: number of groups ``G``.

    Shapes:
        group: ``(E,)``. Returns ``(E,)`` and ``(G,)``.

    Returns:
        ``(slot, counts)``: ``slot[e]`` is how many earlier entries share ``group[e]``;
        ``counts[g]`` the size of group ``g``.
    """
    group = group.long()
    counts = torch.bincount(group, minlength=num_groups)
    order = torch.sort(group, stable=True).indices
    start = torch.cumsum(counts, 0) - counts
    slot = torch.empty_like(group)
    slot[order] = torch.arange(group.numel(), device=group.device) - start[group[order]]
    return slot, counts


@dataclass(frozen=True)
class VectorLayout:
    """Where each vector row of a flat batch sits in the padded ``(B, N, P, D)`` map.

    Attributes:
        scene: ``(V,)`` long, ``b`` of every row.
        element: ``(V,)`` long, ``n`` of every row.
        point: ``(V,)`` long, ``p`` of every row.
        element_mask: ``(B, N)`` bool, True for polylines holding at least one row.
        point_mask: ``(B, N, P)`` bool, True where a row sits.
    """

    scene: torch.Tensor
    element: torch.Tensor
    point: torch.Tensor
    element_mask: torch.Tensor
    point_mask: torch.Tensor

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(B, N, P)``."""
        b, n, p = self.point_mask.shape
        return b, n, p

    @property
    def num_rows(self) -> int:
        """``V``."""
        return int(self.scene.numel())

    def to_dense(self, rows: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        """Scatter rows into the padded map; padding holds ``fill``. Differentiable.

        Shapes:
            rows: ``(V, D)``. Returns ``(B, N, P, D)``.

        Raises:
            ValueError: ``rows`` does not have ``V`` rows.
        """
        if rows.dim() != 2 or rows.shape[0] != self.num_rows:
            raise ValueError(f"rows must have shape (V={self.num_rows}, D), got {tuple(rows.shape)}")
        dense = rows.new_full((*self.shape, rows.shape[1]), fill)
        return dense.index_put((self.scene, self.element, self.point), rows)

    def to_rows(self, dense: torch.Tensor) -> torch.Tensor:
        """Gather the rows back from a padded map, in the original row order. Differentiable.

        Shapes:
            dense: ``(B, N, P, D)``. Returns ``(V, D)``.

        Raises:
            ValueError: ``dense`` is not ``(B, N, P, D)`` with this layout's ``(B, N, P)``.
        """
        if dense.dim() != 4 or tuple(dense.shape[:3]) != self.shape:
            raise ValueError(
                f"dense must have shape (B, N, P, D) = {(*self.shape, 'D')}, got {tuple(dense.shape)}"
            )
        return dense[self.scene, self.element, self.point]


def vector_layout(
    polyline_index: torch.Tensor,
    polyline_batch: torch.Tensor,
    num_scenes: int | None = None,
    min_points: int = 1,
) -> VectorLayout:
    """The padded layout of a flat batch of vectors (see the module docstring).

    Args:
        polyline_index: polyline of every vector row, values in ``[0, L)``.
        polyline_batch: scene of every polyline, values in ``[0, B)``.
        num_scenes: ``B``; ``polyline_batch.max() + 1`` (0 without polylines) when None.
        min_points: pad ``P`` up to at least this (e.g. a diffusion model's ``min_points``); the
            extra points are invalid.

    Shapes:
        polyline_index: ``(V,)``; polyline_batch: ``(L,)``.

    Returns:
        The :class:`VectorLayout`, with ``N`` the most polylines of a scene and ``P`` the most
        vectors of a polyline (at least ``min_points``).

    Raises:
        TypeError: an index is not an integer tensor.
        ValueError: an index is not 1-D, out of range, or the two are on different devices.
    """
    polyline_index = check_index("polyline_index", polyline_index, "(V,)")
    polyline_batch = check_index("polyline_batch", polyline_batch, "(L,)")
    if polyline_index.device != polyline_batch.device:
        raise ValueError(
            f"polyline_index is on {polyline_index.device} but polyline_batch is on {polyline_batch.device}"
        )
    num_polylines = polyline_batch.numel()
    if polyline_index.numel() and (
        int(polyline_index.min()) < 0 or int(polyline_index.max()) >= num_polylines
    ):
        raise ValueError(
            f"polyline_index values must lie in [0, L={num_polylines}) (L = len(polyline_batch)), "
            f"got range [{int(polyline_index.min())}, {int(polyline_index.max())}]"
        )
    if num_polylines and int(polyline_batch.min()) < 0:
        raise ValueError(f"polyline_batch values must be >= 0, got {int(polyline_batch.min())}")
    inferred = int(polyline_batch.max()) + 1 if num_polylines else 0
    if num_scenes is None:
        num_scenes = inferred
    elif num_scenes < inferred:
        raise ValueError(f"num_scenes={num_scenes} but polyline_batch refers to scene {inferred - 1}")
    element_slot, per_scene = group_slots(polyline_batch, num_scenes)
    point_slot, per_polyline = group_slots(polyline_index, num_polylines)
    n = int(per_scene.max()) if num_scenes else 0
    p = max(int(per_polyline.max()) if num_polylines else 0, int(min_points))
    scene = polyline_batch[polyline_index]
    element = element_slot[polyline_index]
    point_mask = torch.zeros(num_scenes, n, p, dtype=torch.bool, device=polyline_index.device)
    point_mask[scene, element, point_slot] = True
    return VectorLayout(scene, element, point_slot, point_mask.any(-1), point_mask)
