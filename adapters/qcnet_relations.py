"""QCNet's map relations recomputed from a ``HeteroData``, for the online map and its ground truth.

Each stage of :mod:`mapdiffusion.adapters.qcnet` refines one family of flat rows:

* ``pt2pl``: the descriptor of every ``map_point -> map_polygon`` edge,
  ``[|d_xy| (m), angle (rad), (d_z (m),) Δheading (rad)]`` as QCNet's ``r_pt2pl``, laid out as the
  ordered point sequence of each polygon (:func:`~mapdiffusion.adapters.qcnet_layout.sequence_layout`);
* ``pl2pl``: the same descriptor over QCNet's merged polygon edges (lane topology plus the
  ``pl2pl_radius`` proximity graph, rebuilt here with the host's rule), laid out as the unordered
  set of edges into each target polygon (:func:`~mapdiffusion.adapters.qcnet_layout.set_layout`);
* ``cart``: every point's position (m, centred on its scene) and optionally its orientation (rad),
  laid out as the ordered point sequence of its polygon; :func:`apply_cart` then recomputes every
  field QCNet derives from the points, so the encoder sees one consistent refined map.

The ground-truth rows are computed by the same formulas on the same rows (the same edges, the same
points) from the ground-truth fields of :mod:`mapdiffusion.adapters.qcnet_ground_truth`. The fields,
descriptors and vocabularies are QCNet's, from :mod:`mapdiffusion.models.qcnet_fields`.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch_geometric.data import Batch, HeteroData

from mapdiffusion.graph import merge_edges, radius_graph, scatter_mean
from mapdiffusion.models.qcnet_fields import (
    PL2PL,
    PT2PL,
    PolygonToPolygonType,
    point_successors,
    polygon_anchors,
    relative_descriptors,
    segment_magnitude,
    segment_orientation,
    wrap_angle,
)

from .qcnet_ground_truth import field
from .qcnet_layout import PaddedLayout, sequence_layout, set_layout

#: Default pl2pl neighbour cap, hard-coded upstream.
PL2PL_MAX_NUM_NEIGHBORS = 300


@dataclass(frozen=True)
class Relation:
    """The rows one stage refines, where they go in the padded layout, and their ground truth.

    Attributes:
        layout: slots of the rows in the ``(B, N, P)`` layout.
        rows: ``(E, D)`` online rows in the host's channel order.
        target: ``(E, D)`` ground-truth rows, or ``None`` when not asked for.
        edge_index: ``(2, E)`` the edges of the rows (pt2pl, pl2pl) or ``None`` (cart).
        center: ``(E, C)`` the scene centre subtracted from each cart row's position (m), or ``None``.
    """

    layout: PaddedLayout
    rows: torch.Tensor
    target: torch.Tensor | None = None
    edge_index: torch.Tensor | None = None
    center: torch.Tensor | None = None


def polar_order(input_dim: int) -> list[int]:
    """Column permutation between QCNet's descriptor and :func:`~mapdiffusion.codecs.polar`'s order.

    QCNet writes ``[dist, angle, (d_z,) Δheading]``; ``polar`` wants ``[dist, angle, Δheading,
    (d_z)]``. The permutation is its own inverse.
    """
    return [0, 1, 2] if input_dim == 2 else [0, 1, 3, 2]


def scenes(data: HeteroData) -> tuple[torch.Tensor, int]:
    """The scene of every polygon and the scene count (one for a plain ``HeteroData``)."""
    pl = data["map_polygon"]
    num = int(pl.num_nodes or 0)
    device = pl["position"].device
    if isinstance(data, Batch):
        return pl["batch"].long(), int(data.num_graphs)
    return torch.zeros(num, dtype=torch.long, device=device), 1


def _nodes(data: HeteroData, node: str, input_dim: int, gt: bool, orientation: bool = True):
    """Positions ``(N, input_dim)`` (m) and orientations ``(N,)`` (rad, or None) of one node type."""
    num = int(data[node].num_nodes or 0)
    prefix = "gt_" if gt else ""
    pos = field(data, node, prefix + "position", num, input_dim)[:, :input_dim]
    orient = field(data, node, prefix + "orientation", num) if orientation else None
    return pos, orient


def _geometry(data: HeteroData, input_dim: int, gt: bool):
    return (
        *_nodes(data, "map_point", input_dim, gt),
        *_nodes(data, "map_polygon", input_dim, gt),
    )


def pt2pl_relation(data: HeteroData, input_dim: int, min_points: int, gt: bool = False) -> Relation:
    """The pt2pl descriptors, as ordered point sequences per polygon, per scene.

    Shapes:
        rows, target: ``(E_pt2pl, input_dim + 1)``; layout ``(B scenes, N polygons, P points)``.
    """
    edge_index = data[PT2PL]["edge_index"]
    batch, num_scenes = scenes(data)
    layout = sequence_layout(edge_index[1], edge_index[0], batch, num_scenes, min_points)
    rows = relative_descriptors(*_geometry(data, input_dim, False), edge_index)
    target = relative_descriptors(*_geometry(data, input_dim, True), edge_index) if gt else None
    return Relation(layout, rows, target, edge_index)


def pl2pl_edges(
    data: HeteroData, pos_pl: torch.Tensor, radius: float, max_num_neighbors: int
) -> torch.Tensor:
    """QCNet's merged pl2pl edges: the ``radius`` graph (m) of the polygons, merged with the topology.

    Upstream builds them inside ``forward``: ``radius_graph(pos_pl[:, :2], r, batch (of a Batch),
    loop=False, max_num_neighbors)`` typed ``NONE``, merged with
    ``data['map_polygon', 'to', 'map_polygon']`` by ``coalesce(reduce='max')``.

    Shapes:
        pos_pl: ``(N_pl, >=2)``. Returns ``(2, E)``, row 0 source, row 1 target, sorted by source.
    """
    store = data[PL2PL]
    batch = data["map_polygon"]["batch"] if isinstance(data, Batch) else None
    radius_edges = radius_graph(
        pos_pl[:, :2], r=radius, batch=batch, loop=False, max_num_neighbors=max_num_neighbors
    )
    radius_type = torch.full(
        (radius_edges.size(1),),
        int(PolygonToPolygonType.NONE),
        dtype=torch.uint8,
        device=radius_edges.device,
    )
    edge_index, _ = merge_edges(
        [radius_edges, store["edge_index"]], [radius_type, store["type"]], reduce="max"
    )
    return edge_index


def pl2pl_relation(
    data: HeteroData, input_dim: int, radius: float, max_num_neighbors: int, gt: bool = False
) -> Relation:
    """The pl2pl descriptors over the merged edges, as the unordered set of edges into each target.

    The edges are built from the *online* polygon positions; the ground truth is evaluated on them.

    Shapes:
        rows, target: ``(E_pl2pl, input_dim + 1)``; layout ``(B targets, N in-degree, 1)``.
    """
    pos_pl, orient_pl = _nodes(data, "map_polygon", input_dim, False)
    edge_index = pl2pl_edges(data, pos_pl, radius, max_num_neighbors)
    rows = relative_descriptors(pos_pl, orient_pl, pos_pl, orient_pl, edge_index)
    target = None
    if gt:
        gt_pos, gt_orient = _nodes(data, "map_polygon", input_dim, True)
        target = relative_descriptors(gt_pos, gt_orient, gt_pos, gt_orient, edge_index)
    return Relation(set_layout(edge_index[1]), rows, target, edge_index)


def cart_relation(
    data: HeteroData, input_dim: int, orientation: bool, min_points: int, gt: bool = False
) -> Relation:
    """Point positions (m, minus their scene's mean point) [and orientations (rad)] per polygon.

    Each point must belong to at most one polygon (one pt2pl edge), as QCNet's maps do.

    Shapes:
        rows, target: ``(E_pt2pl, input_dim [+ 1])``, one row per pt2pl edge (its source point).

    Raises:
        ValueError: a point is the source of several pt2pl edges.
    """
    edge_index = data[PT2PL]["edge_index"]
    src = edge_index[0]
    if src.numel() != torch.unique(src).numel():
        raise ValueError(
            "the cart stage needs every map_point in at most one polygon, but "
            "data['map_point', 'to', 'map_polygon'].edge_index repeats a source point"
        )
    batch, num_scenes = scenes(data)
    layout = sequence_layout(edge_index[1], src, batch, num_scenes, min_points)
    scene_of_row = batch[edge_index[1]]

    def rows_of(gt_rows: bool, center: torch.Tensor) -> torch.Tensor:
        pos_pt, orient_pt = _nodes(data, "map_point", input_dim, gt_rows, orientation)
        parts = [pos_pt[src] - center]
        if orientation:
            parts.append(orient_pt[src].unsqueeze(-1))
        return torch.cat(parts, dim=-1)

    pos_pt = _nodes(data, "map_point", input_dim, False, orientation=False)[0]
    means = scatter_mean(pos_pt[src].detach(), scene_of_row, 0, num_scenes)
    center = means[scene_of_row]
    rows = rows_of(False, center)
    return Relation(layout, rows, rows_of(True, center) if gt else None, edge_index, center)


def _turn(theta: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """``theta + delta`` (rad) on ``theta``'s branch: exactly ``theta`` where ``delta`` is 0, within
    ``[-pi, pi]`` when ``theta`` is, and differentiable in both."""
    two_pi = 2.0 * math.pi
    turns = torch.round((theta + delta) / two_pi) - torch.round(theta / two_pi)
    return theta + (delta - two_pi * turns)


def apply_cart(
    data: HeteroData, relation: Relation, refined: torch.Tensor, input_dim: int, orientation: bool
) -> HeteroData:
    """A shallow copy of ``data`` holding the refined points and every field QCNet derives from them.

    Positions move by ``refined - rows``; columns beyond ``input_dim`` and points outside every
    polygon are kept. Then, by QCNet's definitions (:mod:`mapdiffusion.models.qcnet_fields`), each
    derived field changes by as much as its definition changes from the online to the refined
    points (so it *is* the definition on the refined points wherever the online field was the
    definition on the online points, and an unchanged row leaves every field bit for bit):

    * ``map_point.orientation``: the refined orientations when the cart codec refines them;
      otherwise each segment's turn, ``atan2`` of ``q_{k+1} - q_k`` with ``q`` the refined
      starts of two consecutive points of a sub-polyline (:func:`point_successors`); the last
      point of a sub-polyline, whose end vertex the graph does not hold, turns with the point
      before it (a lone point keeps its orientation);
    * ``map_point.magnitude``: ``|q_{k+1} - q_k|_xy`` the same way; the last point's segment keeps
      its length (its end vertex follows its start along the point's refined orientation);
    * ``map_point.height`` (``input_dim = 3``): the segment's z change, likewise;
    * ``map_polygon.position`` / ``orientation`` / ``height``: the pose of the polygon's anchor, its
      first ``CENTER`` point (:func:`polygon_anchors`): the polygon moves with the anchor's
      position and turns with its orientation (and height change).

    The encoder's own relative descriptors (pt2pl, pl2pl and the pl2pl radius graph) are then
    computed from these fields. ``data`` and its stores are not modified.

    Shapes:
        refined: ``(E_pt2pl, input_dim [+ 1])`` like ``relation.rows``.
    """
    src, dst = relation.edge_index[0], relation.edge_index[1]
    pt, pl = data["map_point"], data["map_polygon"]
    position = pt["position"]
    moved = position[src, :input_dim] + (refined[:, :input_dim] - relation.rows[:, :input_dim])
    moved = torch.cat([moved, position[src, input_dim:]], dim=-1)
    new_position = position.index_copy(0, src, moved)
    out = copy.copy(data)
    out["map_point"].position = new_position

    side = pt["side"][src] if "side" in pt else None
    successor = point_successors(src, dst, side, position.size(0))
    first = torch.nonzero(successor >= 0).squeeze(-1)  # points whose segment ends at a point
    second = successor[first]
    old_seg = position[second, :input_dim] - position[first, :input_dim]
    new_seg = new_position[second, :input_dim] - new_position[first, :input_dim]

    if "magnitude" in pt:
        magnitude = pt["magnitude"]
        change = segment_magnitude(new_seg) - segment_magnitude(old_seg)
        out["map_point"].magnitude = magnitude.index_copy(
            0, first, (magnitude[first] + change.to(magnitude.dtype)).clamp_min(0.0)
        )
    new_height = old_height = None
    if input_dim == 3 and "height" in pt:
        old_height = pt["height"]
        change = (new_seg[:, 2] - old_seg[:, 2]).to(old_height.dtype)
        new_height = old_height.index_copy(0, first, old_height[first] + change)
        out["map_point"].height = new_height

    old_orient = pt["orientation"]
    if orientation:
        new_orient = old_orient.index_copy(0, src, refined[:, input_dim].to(old_orient.dtype))
    else:
        turn = wrap_angle(segment_orientation(new_seg) - segment_orientation(old_seg))
        delta = torch.zeros_like(old_orient, dtype=turn.dtype).index_copy(0, first, turn)
        last = successor[second] < 0  # the last point of a sub-polyline turns with its predecessor
        delta = delta.index_copy(0, second[last], turn[last])
        new_orient = _turn(old_orient, delta.to(old_orient.dtype))
    out["map_point"].orientation = new_orient

    anchor = polygon_anchors(src, dst, side, int(pl.num_nodes or 0))
    polygon = torch.nonzero(anchor >= 0).squeeze(-1)
    anchor = anchor[polygon]
    pos_pl = pl["position"]
    shift = (new_position[anchor, :input_dim] - position[anchor, :input_dim]).to(pos_pl.dtype)
    anchored = torch.cat([pos_pl[polygon, :input_dim] + shift, pos_pl[polygon, input_dim:]], dim=-1)
    out["map_polygon"].position = pos_pl.index_copy(0, polygon, anchored)
    orient_pl = pl["orientation"]
    turn = wrap_angle(new_orient[anchor] - old_orient[anchor]).to(orient_pl.dtype)
    out["map_polygon"].orientation = orient_pl.index_copy(0, polygon, _turn(orient_pl[polygon], turn))
    if new_height is not None and "height" in pl:
        height_pl = pl["height"]
        change = (new_height[anchor] - old_height[anchor]).to(height_pl.dtype)
        out["map_polygon"].height = height_pl.index_copy(0, polygon, height_pl[polygon] + change)
    return out


def check_descriptors(
    relation: str, hooked: torch.Tensor, recomputed: torch.Tensor, tolerance: float = 1e-3
) -> None:
    """Raise unless the host's descriptors match the adapter's recomputation.

    Distances (m) must agree within ``tolerance`` (plus 1e-4 relative), angles (rad) within
    ``tolerance`` after wrapping their difference.

    Shapes:
        hooked, recomputed: ``(E, input_dim + 1)``.

    Raises:
        RuntimeError: the edge count or the values differ.
    """
    why = (
        f"the host encoder's {relation} relation differs from the adapter's recomputation (QCNet's "
        "rule: pt2pl edges from data['map_point', 'to', 'map_polygon']; pl2pl edges = radius_graph"
        "(pos_pl[:, :2], pl2pl_radius, loop=False, max_num_neighbors=300) merged with "
        "data['map_polygon', 'to', 'map_polygon'] by coalesce(reduce='max'); descriptors "
        "[|d_xy|, angle, (d_z,) Δheading]). The host builds its edges or descriptors another way, "
        "so the refined rows would not line up with the host's"
    )
    if hooked.shape != recomputed.shape:
        raise RuntimeError(
            f"{why}: the host passed {tuple(hooked.shape)} descriptors, the adapter recomputed "
            f"{tuple(recomputed.shape)}"
        )
    if hooked.numel() == 0:
        return
    a, b = hooked.detach(), recomputed.detach().to(hooked.dtype)
    angles = [1, a.size(1) - 1]
    linear = [c for c in range(a.size(1)) if c not in angles]
    lin_err = (a[:, linear] - b[:, linear]).abs() - 1e-4 * b[:, linear].abs()
    ang_err = wrap_angle(a[:, angles] - b[:, angles]).abs()
    worst = max(float(lin_err.max()), float(ang_err.max()))
    if not worst <= tolerance or not math.isfinite(worst):
        raise RuntimeError(f"{why}: the largest difference is {worst:.3g}")
