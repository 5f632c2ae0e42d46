"""QCNet's map graph defined once: its keys, vocabularies, fields, angles and relative descriptor.

Everything here is what upstream QCNet (Zhou et al., CVPR 2023) means by its map graph, written
once and imported by everything that builds or reads that graph: the builder
(:func:`~mapdiffusion.models.map_to_heterodata`), the reference encoder
(:class:`~mapdiffusion.models.QCNetMapEncoder`) and the adapter (``mapdiffusion.adapters.qcnet``),
so that the adapter's recomputations are QCNet's definitions, not a copy of them.

**Fields** (upstream ``ArgoverseV2Dataset.get_map_features``). A polygon is a lane (or crossing)
made of up to three *sub-polylines*: its left boundary, right boundary and centerline, told apart
by ``map_point.side`` (:class:`PointSide`). Each segment ``v = q_{k+1} - q_k`` of a sub-polyline
becomes one ``map_point``:

==========================  ===============================================  ====
field                       definition                                       unit
==========================  ===============================================  ====
``map_point.position``      the segment's start ``q_k``                      m
``map_point.orientation``   ``atan2(v_y, v_x)`` (:func:`segment_orientation`)  rad
``map_point.magnitude``     ``|v_xy|`` (:func:`segment_magnitude`)           m
``map_point.height``        ``v_z`` (3-D only)                               m
``map_polygon.position``    the centerline's first vertex                    m
``map_polygon.orientation`` the heading of the centerline's first segment    rad
``map_polygon.height``      the z change of that segment (3-D only)          m
==========================  ===============================================  ====

A sub-polyline's points are consecutive in point order (:func:`point_successors`), and the polygon's
pose is that of its *anchor*, the first ``CENTER`` point (:func:`polygon_anchors`): its position,
orientation and height. Upstream's crossings differ only in the polygon orientation (the heading
from the start to the end of the crossing, not of its first segment) and are added twice, once
reversed; mapdiffusion's builder keeps one polygon per element.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import torch

PT2PL = ("map_point", "to", "map_polygon")
PL2PL = ("map_polygon", "to", "map_polygon")


# ---------------------------------------------------------------------- angles
def wrap_angle(angle: torch.Tensor, min_val: float = -math.pi, max_val: float = math.pi) -> torch.Tensor:
    """Wrap angles (rad) into ``[min_val, max_val)``, as QCNet's ``utils.geometry`` does.

    ``min_val + (angle + max_val) mod (max_val - min_val)``, which for the default range maps
    ``pi`` to ``-pi`` (and 0 to exactly 0).

    Shapes:
        angle: any shape; returns the same shape.
    """
    return min_val + (angle + max_val) % (max_val - min_val)


def angle_between_2d_vectors(ctr_vector: torch.Tensor, nbr_vector: torch.Tensor) -> torch.Tensor:
    """Signed angle (rad, in ``[-pi, pi]``) that rotates ``ctr_vector`` onto ``nbr_vector``.

    ``atan2(ctr x nbr, ctr . nbr)``: positive when ``nbr_vector`` lies counter-clockwise of
    ``ctr_vector``. Only the first two components are used.

    Args:
        ctr_vector: reference direction (need not be unit length).
        nbr_vector: the vector whose bearing is measured.

    Shapes:
        ctr_vector, nbr_vector: ``(..., >=2)``, broadcastable. Returns ``(...)``.
    """
    cross = ctr_vector[..., 0] * nbr_vector[..., 1] - ctr_vector[..., 1] * nbr_vector[..., 0]
    dot = (ctr_vector[..., :2] * nbr_vector[..., :2]).sum(dim=-1)
    return torch.atan2(cross, dot)


# ---------------------------------------------------------------------- vocabularies
class PolygonType(enum.IntEnum):
    """Argoverse 2 lane (polygon) type; a pedestrian crossing is ``PEDESTRIAN``."""

    VEHICLE = 0
    BIKE = 1
    BUS = 2
    PEDESTRIAN = 3


class PolygonIsIntersection(enum.IntEnum):
    """Whether a polygon lies in an intersection; ``NONE`` when unknown (e.g. crossings)."""

    TRUE = 0
    FALSE = 1
    NONE = 2


class PointType(enum.IntEnum):
    """Argoverse 2 lane-mark type of a map point; ``CROSSWALK`` and ``CENTERLINE`` are QCNet's."""

    DASH_SOLID_YELLOW = 0
    DASH_SOLID_WHITE = 1
    DASHED_WHITE = 2
    DASHED_YELLOW = 3
    DOUBLE_SOLID_YELLOW = 4
    DOUBLE_SOLID_WHITE = 5
    DOUBLE_DASH_YELLOW = 6
    DOUBLE_DASH_WHITE = 7
    SOLID_YELLOW = 8
    SOLID_WHITE = 9
    SOLID_DASH_WHITE = 10
    SOLID_DASH_YELLOW = 11
    SOLID_BLUE = 12
    NONE = 13
    UNKNOWN = 14
    CROSSWALK = 15
    CENTERLINE = 16


class PointSide(enum.IntEnum):
    """Which polyline of its polygon a point lies on: left or right boundary, or centerline."""

    LEFT = 0
    RIGHT = 1
    CENTER = 2


class PolygonToPolygonType(enum.IntEnum):
    """Relation of a pl2pl edge's source to its target; ``NONE`` marks a radius-only edge.

    Upstream's convention: an edge ``src -> dst`` of type ``PRED`` says ``src`` is a predecessor
    of ``dst``; ``SUCC``, ``LEFT`` and ``RIGHT`` likewise (successor, left and right neighbour).
    """

    NONE = 0
    PRED = 1
    SUCC = 2
    LEFT = 3
    RIGHT = 4


class ElementType(enum.IntEnum):
    """Polygon and point type of the ``nuscenes`` path (mapdiffusion's extension)."""

    DIVIDER = 0
    BOUNDARY = 1
    PED_CROSSING = 2
    CENTERLINE = 3


@dataclass(frozen=True)
class DatasetVocabulary:
    """The vocabularies and coordinate dimensions a QCNet map encoder accepts for one dataset.

    The ``argoverse_v2`` members and their order are upstream's (``_polygon_types``,
    ``_polygon_is_intersections``, ``_point_types``, ``_point_sides``,
    ``_polygon_to_polygon_types``), so codes and the embedding tables sized ``len(Enum)`` from
    them are interchangeable with upstream's. ``nuscenes`` is mapdiffusion's extension for 2-D
    vectorised maps: upstream ships no such dataset path.

    Attributes:
        point_type: Enum of ``map_point.type``.
        polygon_type: Enum of ``map_polygon.type``.
        input_dims: accepted values of ``input_dim`` (2: x, y; 3: x, y, z).
    """

    point_type: type[enum.IntEnum]
    polygon_type: type[enum.IntEnum]
    input_dims: tuple[int, ...]

    point_side: type[enum.IntEnum] = PointSide
    polygon_is_intersection: type[enum.IntEnum] = PolygonIsIntersection
    polygon_to_polygon_type: type[enum.IntEnum] = PolygonToPolygonType


DATASET_VOCABULARIES: dict[str, DatasetVocabulary] = {
    "argoverse_v2": DatasetVocabulary(PointType, PolygonType, input_dims=(2, 3)),
    "nuscenes": DatasetVocabulary(ElementType, ElementType, input_dims=(2,)),
}


def dataset_vocabulary(dataset: str) -> DatasetVocabulary:
    """The :class:`DatasetVocabulary` of ``dataset``.

    Raises:
        ValueError: ``dataset`` is not one of :data:`DATASET_VOCABULARIES`.
    """
    try:
        return DATASET_VOCABULARIES[dataset]
    except KeyError:
        raise ValueError(f"dataset must be one of {sorted(DATASET_VOCABULARIES)}, got {dataset!r}") from None


# ---------------------------------------------------------------------- fields
def segment_orientation(vectors: torch.Tensor) -> torch.Tensor:
    """``map_point.orientation`` of segments: their heading ``atan2(v_y, v_x)`` (rad).

    Shapes:
        vectors: ``(..., C)`` segment vectors (m), ``C >= 2``. Returns ``(...)``.
    """
    return torch.atan2(vectors[..., 1], vectors[..., 0])


def segment_magnitude(vectors: torch.Tensor) -> torch.Tensor:
    """``map_point.magnitude`` of segments: their planar length ``|v_xy|`` (m).

    Shapes:
        vectors: ``(..., C)`` segment vectors (m), ``C >= 2``. Returns ``(...)``.
    """
    return torch.norm(vectors[..., :2], p=2, dim=-1)


def point_successors(
    point: torch.Tensor, polygon: torch.Tensor, side: torch.Tensor | None, num_points: int
) -> torch.Tensor:
    """The next point of every point along its sub-polyline (same polygon, same side), or -1.

    A sub-polyline's points follow each other in point-index order; its last point (whose
    segment ends at a vertex the graph does not hold) has no successor.

    Args:
        point: the points of the pt2pl edges (row 0 of ``edge_index``).
        polygon: their polygons (row 1).
        side: their :class:`PointSide` codes, or ``None`` (one sub-polyline per polygon).
        num_points: ``N_pt``.

    Shapes:
        point, polygon, side: ``(E,)``. Returns ``(N_pt,)`` long; -1 for points without a
        successor and points in no polygon.
    """
    point, polygon = point.long(), polygon.long()
    side = torch.zeros_like(point) if side is None else side.long()
    order = torch.argsort(point, stable=True)
    order = order[torch.argsort(side[order], stable=True)]
    order = order[torch.argsort(polygon[order], stable=True)]
    pt, pl, sd = point[order], polygon[order], side[order]
    same = (pl[1:] == pl[:-1]) & (sd[1:] == sd[:-1])
    successor = torch.full((num_points,), -1, dtype=torch.long, device=point.device)
    successor[pt[:-1][same]] = pt[1:][same]
    return successor


def polygon_anchors(
    point: torch.Tensor, polygon: torch.Tensor, side: torch.Tensor | None, num_polygons: int
) -> torch.Tensor:
    """The anchor of every polygon: its first ``CENTER`` point, else its first point, else -1.

    The anchor is the centerline's first vertex, so the polygon's pose is the anchor's: its
    position, its orientation and (3-D) its height.

    Args:
        point: the points of the pt2pl edges (row 0 of ``edge_index``).
        polygon: their polygons (row 1).
        side: their :class:`PointSide` codes, or ``None`` (every point counts as ``CENTER``).
        num_polygons: ``N_pl``.

    Shapes:
        point, polygon, side: ``(E,)``. Returns ``(N_pl,)`` long.
    """
    point, polygon = point.long(), polygon.long()
    span = int(point.max()) + 1 if point.numel() else 1
    off_center = (side.long() != int(PointSide.CENTER)).long() if side is not None else 0
    key = point + off_center * span
    first = torch.full((num_polygons,), 2 * span, dtype=torch.long, device=point.device)
    first = first.scatter_reduce(0, polygon, key, reduce="amin", include_self=True)
    return torch.where(first < 2 * span, first % span, torch.full_like(first, -1))


# ---------------------------------------------------------------------- relations
def relative_descriptors(
    pos_src: torch.Tensor,
    orient_src: torch.Tensor,
    pos_dst: torch.Tensor,
    orient_dst: torch.Tensor,
    edge_index: torch.Tensor,
) -> torch.Tensor:
    """QCNet's relative descriptor of every edge ``src -> dst``, in the target's frame.

    With ``d = pos_src[j] - pos_dst[i]`` and the target heading ``theta_i``:
    ``[|d_xy| (m), angle from (cos theta_i, sin theta_i) to d_xy (rad), wrap(theta_j - theta_i)
    (rad)]``, with ``d_z`` (m) inserted before the last entry when positions are 3-D.

    Args:
        pos_src: source positions (m).
        orient_src: source headings (rad).
        pos_dst: target positions (m).
        orient_dst: target headings (rad).
        edge_index: edges, row 0 indexing sources and row 1 targets.

    Shapes:
        pos_src: ``(N_src, C)`` with ``C`` 2 or 3; orient_src: ``(N_src,)``;
        pos_dst: ``(N_dst, C)``; orient_dst: ``(N_dst,)``; edge_index: ``(2, E)``.
        Returns ``(E, C + 1)``.

    Raises:
        ValueError: ``C`` is not 2 or 3, or the two position sets differ in ``C``.
    """
    if pos_src.dim() != 2 or pos_src.size(1) not in (2, 3) or pos_dst.shape[1:] != pos_src.shape[1:]:
        raise ValueError(
            "pos_src and pos_dst must have shapes (N_src, C) and (N_dst, C) with C in (2, 3), "
            f"got {tuple(pos_src.shape)} and {tuple(pos_dst.shape)}"
        )
    src, dst = edge_index[0], edge_index[1]
    rel_pos = pos_src[src] - pos_dst[dst]
    rel_orient = wrap_angle(orient_src[src] - orient_dst[dst])
    heading = torch.stack([orient_dst.cos(), orient_dst.sin()], dim=-1)[dst]
    parts = [
        torch.norm(rel_pos[:, :2], p=2, dim=-1),
        angle_between_2d_vectors(ctr_vector=heading, nbr_vector=rel_pos[:, :2]),
    ]
    if pos_src.size(1) == 3:
        parts.append(rel_pos[:, -1])
    parts.append(rel_orient)
    return torch.stack(parts, dim=-1)
