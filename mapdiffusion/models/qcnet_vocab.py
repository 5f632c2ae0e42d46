"""The categorical vocabularies of QCNet's map graph, one Enum each, and their per-dataset sets.

Defined in :mod:`mapdiffusion.models.qcnet_fields` with the rest of QCNet's map graph (upstream's
members and order for ``argoverse_v2``; ``nuscenes`` is mapdiffusion's 2-D extension); this module
keeps the names importable from where they used to live.
"""

from __future__ import annotations

from mapdiffusion.models.qcnet_fields import (
    DATASET_VOCABULARIES,
    DatasetVocabulary,
    ElementType,
    PointSide,
    PointType,
    PolygonIsIntersection,
    PolygonToPolygonType,
    PolygonType,
    dataset_vocabulary,
)

__all__ = [
    "DATASET_VOCABULARIES",
    "DatasetVocabulary",
    "ElementType",
    "PointSide",
    "PointType",
    "PolygonIsIntersection",
    "PolygonToPolygonType",
    "PolygonType",
    "dataset_vocabulary",
]
