"""Padded layouts: QCNet's flat edge (or point) lists as ``(B, N, P, D)`` maps and back, exactly.

QCNet keeps every relation as a flat list: one row per pt2pl edge, one per pl2pl edge. A
:class:`~mapdiffusion.MapDiffusion` wants padded maps ``(B, N, P, D)`` with masks ``(B, N)`` /
``(B, N, P)`` (True = valid). A :class:`PaddedLayout` records, for every row of the flat list, the
slot it takes in the padded tensor; :meth:`PaddedLayout.gather` and :meth:`PaddedLayout.scatter`
move rows there and back by pure indexing, so a round trip returns every row bit for bit and keeps
the autograd graph.

Two groupings are provided:

* :func:`sequence_layout`: rows are the points of polygons, kept in point order (an *ordered*
  sequence along P); polygons are the elements N of their scene B.
* :func:`set_layout`: rows are the edges into a target polygon, an *unordered* set along N with
  ``P = 1``; every target is its own batch entry B. Only permutation-equivariant operations may
  run across N (the cores' masked element attention does).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class PaddedLayout:
    """Where each of ``E`` flat rows sits in a padded ``(B, N, P)`` layout.

    Attributes:
        slot: ``(E,)`` long, the row's flat index into ``B * N * P``; all distinct.
        element_mask: ``(B, N)`` bool, True for elements holding at least one row.
        point_mask: ``(B, N, P)`` bool, True for slots holding a row.
        shape: ``(B, N, P)``.
    """

    slot: torch.Tensor
    element_mask: torch.Tensor
    point_mask: torch.Tensor
    shape: tuple[int, int, int]

    @property
    def num_rows(self) -> int:
        """``E``, the number of flat rows."""
        return int(self.slot.numel())

    def gather(self, rows: torch.Tensor) -> torch.Tensor:
        """Flat rows into the padded layout; empty slots are zero.

        Shapes:
            rows: ``(E, D)``. Returns ``(B, N, P, D)``.

        Raises:
            ValueError: ``rows`` is not ``(E, D)`` for this layout's ``E``.
        """
        if rows.dim() != 2 or rows.size(0) != self.num_rows:
            raise ValueError(f"rows must have shape (E={self.num_rows}, D), got {tuple(rows.shape)}")
        b, n, p = self.shape
        padded = rows.new_zeros(b * n * p, rows.size(1))
        padded = padded.index_copy(0, self.slot, rows)
        return padded.view(b, n, p, rows.size(1))

    def scatter(self, padded: torch.Tensor) -> torch.Tensor:
        """The padded layout back to flat rows (the inverse of :meth:`gather` on valid slots).

        Shapes:
            padded: ``(B, N, P, D)``. Returns ``(E, D)``.

        Raises:
            ValueError: ``padded`` does not have this layout's ``(B, N, P)``.
        """
        if padded.dim() != 4 or tuple(padded.shape[:3]) != self.shape:
            raise ValueError(
                f"padded must have shape (B, N, P, D) = {(*self.shape, 'D')}, got {tuple(padded.shape)}"
            )
        return padded.reshape(-1, padded.size(-1))[self.slot]


def _rank_within(group: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Rank of every entry among the entries of its group, in the order given.

    Shapes:
        group: ``(E,)`` long, sorted. Returns ``(E,)`` long.
    """
    counts = torch.bincount(group, minlength=num_groups)
    starts = torch.cumsum(counts, 0) - counts
    return torch.arange(group.numel(), device=group.device) - starts[group]


def _layout(
    batch: torch.Tensor,
    element: torch.Tensor,
    point: torch.Tensor,
    order: torch.Tensor,
    shape: tuple[int, int, int],
) -> PaddedLayout:
    b, n, p = shape
    slot = torch.empty_like(order)
    slot[order] = (batch * n + element) * p + point
    point_mask = torch.zeros(b * n * p, dtype=torch.bool, device=order.device)
    point_mask[slot] = True
    point_mask = point_mask.view(b, n, p)
    return PaddedLayout(slot, point_mask.any(-1), point_mask, shape)


def sequence_layout(
    element_of_row: torch.Tensor,
    order_of_row: torch.Tensor,
    batch_of_element: torch.Tensor,
    num_batches: int,
    min_points: int = 1,
) -> PaddedLayout:
    """Rows grouped into ordered sequences per element, elements grouped per batch entry.

    Element ``e`` takes slot ``e - first element of its batch entry`` along N (elements keep their
    index order); its rows are sorted by ``order_of_row`` along P. For QCNet's pt2pl edges the rows
    are edges, the elements their destination polygons, the order their source point indices and
    the batch entries the scenes of a ``Batch``.

    Args:
        element_of_row: the element of every row.
        order_of_row: sort key of every row within its element (e.g. the point index).
        batch_of_element: the batch entry of every element; sorted (as a ``Batch`` stores it).
        num_batches: ``B`` (scenes); entries without elements are all-invalid rows.
        min_points: pad ``P`` up to at least this many slots (a refiner's ``min_points``).

    Shapes:
        element_of_row, order_of_row: ``(E,)``; batch_of_element: ``(N_el,)``.

    Returns:
        The :class:`PaddedLayout`, ``P`` the largest row count of an element (at least
        ``min_points``), ``N`` the largest element count of a batch entry.

    Raises:
        ValueError: mismatched shapes, an unsorted ``batch_of_element``, or a row pointing at an
            element outside ``batch_of_element``.
    """
    if element_of_row.shape != order_of_row.shape or element_of_row.dim() != 1:
        raise ValueError(
            "element_of_row and order_of_row must both have shape (E,), got "
            f"{tuple(element_of_row.shape)} and {tuple(order_of_row.shape)}"
        )
    if batch_of_element.dim() != 1:
        raise ValueError(f"batch_of_element must have shape (N_el,), got {tuple(batch_of_element.shape)}")
    device = element_of_row.device
    element_of_row, order_of_row = element_of_row.long(), order_of_row.long()
    batch_of_element = batch_of_element.long().to(device)
    num_elements = batch_of_element.numel()
    if num_elements > 1 and bool((batch_of_element[1:] < batch_of_element[:-1]).any()):
        raise ValueError("batch_of_element must be sorted, as torch_geometric's Batch stores it")
    if element_of_row.numel() and (
        int(element_of_row.min()) < 0 or int(element_of_row.max()) >= num_elements
    ):
        raise ValueError(
            f"element_of_row must index the {num_elements} elements, got values in "
            f"[{int(element_of_row.min())}, {int(element_of_row.max())}]"
        )
    element_slot = _rank_within(batch_of_element, num_batches)
    n = int(torch.bincount(batch_of_element, minlength=num_batches).max()) if num_elements else 0
    span = int(order_of_row.max()) + 1 if order_of_row.numel() else 1
    order = torch.argsort(element_of_row * span + order_of_row, stable=True)
    sorted_element = element_of_row[order]
    point = _rank_within(sorted_element, num_elements)
    p = int(point.max()) + 1 if point.numel() else 0
    shape = (num_batches, n, max(p, min_points))
    return _layout(batch_of_element[sorted_element], element_slot[sorted_element], point, order, shape)


def set_layout(target_of_row: torch.Tensor) -> PaddedLayout:
    """Rows grouped as unordered sets by target: ``(B = distinct targets, N = max in-degree, P = 1)``.

    Batch entry ``b`` is the ``b``-th smallest target index that has a row; its rows take slots
    ``0, 1, ...`` along N in the order given. The order carries no meaning: a refiner that is
    permutation-equivariant across N gives the same refined rows, permuted, for any row order.

    Args:
        target_of_row: the target node of every row (row 1 of a pl2pl ``edge_index``).

    Shapes:
        target_of_row: ``(E,)``.

    Returns:
        The :class:`PaddedLayout`; ``(0, 0, 1)`` when there is no row.

    Raises:
        ValueError: ``target_of_row`` is not one-dimensional.
    """
    if target_of_row.dim() != 1:
        raise ValueError(f"target_of_row must have shape (E,), got {tuple(target_of_row.shape)}")
    target = target_of_row.long()
    targets, batch = torch.unique(target, sorted=True, return_inverse=True)
    b = targets.numel()
    order = torch.argsort(batch, stable=True)
    sorted_batch = batch[order]
    element = _rank_within(sorted_batch, b)
    n = int(element.max()) + 1 if element.numel() else 0
    return _layout(sorted_batch, element, torch.zeros_like(element), order, (b, n, 1))
