"""The ground-truth map a QCNet ``HeteroData`` carries for the adapter's diffusion loss.

The simulated (or real) online map and its ground truth correspond point for point and polygon
for polygon, so the ground truth is stored in the same node stores under ``gt_`` keys:

==============================================  =============  ====  =============================
key                                             shape          unit  indexing
==============================================  =============  ====  =============================
``data['map_point']['gt_position']``            ``(N_pt, C)``  m     as ``data['map_point']``
``data['map_point']['gt_orientation']``         ``(N_pt,)``    rad   as ``data['map_point']``
``data['map_polygon']['gt_position']``          ``(N_pl, C)``  m     as ``data['map_polygon']``
``data['map_polygon']['gt_orientation']``       ``(N_pl,)``    rad   as ``data['map_polygon']``
==============================================  =============  ====  =============================

``C`` is at least the encoder's ``input_dim``. ``torch_geometric``'s ``Batch`` collates them like
any node field. :func:`with_ground_truth` copies them from a ground-truth graph built the same way.
"""

from __future__ import annotations

import copy

import torch
from torch_geometric.data import HeteroData

from mapdiffusion.models.qcnet_fields import PT2PL

__all__ = [
    "GT_KEYS",
    "GT_POINT_ORIENTATION",
    "GT_POINT_POSITION",
    "GT_POLYGON_ORIENTATION",
    "GT_POLYGON_POSITION",
    "PT2PL",
    "field",
    "gt_keys",
    "with_ground_truth",
]

#: The ground-truth fields, stored beside the online map's with the same indexing (point ``i`` of the
#: online map is point ``i`` of the ground truth): ``(node type, key)``. Positions ``(N, C)`` (m)
#: with at least the encoder's ``input_dim`` columns; orientations ``(N,)`` (rad).
GT_POINT_POSITION = ("map_point", "gt_position")
GT_POINT_ORIENTATION = ("map_point", "gt_orientation")
GT_POLYGON_POSITION = ("map_polygon", "gt_position")
GT_POLYGON_ORIENTATION = ("map_polygon", "gt_orientation")
GT_KEYS = (GT_POINT_POSITION, GT_POINT_ORIENTATION, GT_POLYGON_POSITION, GT_POLYGON_ORIENTATION)


def gt_keys(stage: str, orientation: bool = True) -> tuple[tuple[str, str], ...]:
    """The ground-truth fields a stage reads (cart reads orientations only when it refines them)."""
    if stage == "pl2pl":
        return (GT_POLYGON_POSITION, GT_POLYGON_ORIENTATION)
    if stage == "cart":
        return (GT_POINT_POSITION, GT_POINT_ORIENTATION) if orientation else (GT_POINT_POSITION,)
    return GT_KEYS


def field(data: HeteroData, node: str, key: str, rows: int, min_cols: int | None = None) -> torch.Tensor:
    """``data[node][key]``, checked to have ``rows`` rows (and ``>= min_cols`` columns).

    Raises:
        KeyError: the field is missing (ground-truth fields are listed in :data:`GT_KEYS`).
        ValueError: the field has the wrong shape.
    """
    store = data[node]
    if key not in store:
        hint = (
            " (the ground-truth map is stored beside the online one; see "
            "mapdiffusion.adapters.qcnet_ground_truth.GT_KEYS and with_ground_truth)"
            if key.startswith("gt_")
            else ""
        )
        raise KeyError(f"data[{node!r}][{key!r}] is missing{hint}")
    value = store[key]
    expected = f"({rows},)" if min_cols is None else f"({rows}, >={min_cols})"
    bad_rank = value.dim() != (1 if min_cols is None else 2)
    if bad_rank or value.size(0) != rows or (min_cols is not None and value.size(1) < min_cols):
        raise ValueError(
            f"data[{node!r}][{key!r}] must have shape {expected} like the online map, "
            f"got {tuple(value.shape)}"
        )
    return value


def with_ground_truth(online: HeteroData, ground_truth: HeteroData) -> HeteroData:
    """A shallow copy of ``online`` carrying ``ground_truth``'s geometry under :data:`GT_KEYS`.

    The two maps must correspond point for point and polygon for polygon (as a simulated online
    map of the same elements with the same point counts does): same node counts and the same
    pt2pl edges. Neither input is modified.

    Raises:
        ValueError: node counts or pt2pl edges differ.
    """
    for node in ("map_point", "map_polygon"):
        a, b = online[node].num_nodes, ground_truth[node].num_nodes
        if a != b:
            raise ValueError(
                f"online and ground_truth must have the same {node} count (1:1 correspondence), "
                f"got {a} and {b}"
            )
    if not torch.equal(online[PT2PL]["edge_index"], ground_truth[PT2PL]["edge_index"]):
        raise ValueError(
            f"online and ground_truth must have the same {PT2PL} edge_index (1:1 correspondence)"
        )
    out = copy.copy(online)
    for node, key in GT_KEYS:
        out[node][key] = ground_truth[node][key.removeprefix("gt_")]
    return out
