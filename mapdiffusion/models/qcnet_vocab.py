"""The categorical vocabularies of QCNet's map graph, one Enum each, and their per-dataset sets.

The ``argoverse_v2`` members and their order are those of upstream QCNet's
``ArgoverseV2Dataset`` (``_polygon_types``, ``_polygon_is_intersections``, ``_point_types``,
``_point_sides``, ``_polygon_to_polygon_types``), so integer codes, and the embedding tables sized
``len(Enum)`` from them, are interchangeable with upstream's. ``nuscenes`` is mapdiffusion's
extension for 2-D vectorised maps (divider / boundary / pedestrian crossing / centerline elements):
upstream QCNet ships no such dataset path.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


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
