"""The vocabularies keep upstream QCNet's sizes and codes."""

from __future__ import annotations

import pytest

from mapdiffusion.models.qcnet_vocab import (
    PointSide,
    PointType,
    PolygonIsIntersection,
    PolygonToPolygonType,
    PolygonType,
    dataset_vocabulary,
)


def test_upstream_sizes_and_codes():
    assert (
        len(PointType),
        len(PointSide),
        len(PolygonType),
        len(PolygonIsIntersection),
        len(PolygonToPolygonType),
    ) == (17, 3, 4, 3, 5)
    assert PointType.CROSSWALK == 15 and PointType.CENTERLINE == 16 and PointType.NONE == 13
    assert PolygonType.PEDESTRIAN == 3 and PolygonIsIntersection.NONE == 2
    assert [t.name for t in PolygonToPolygonType] == ["NONE", "PRED", "SUCC", "LEFT", "RIGHT"]


def test_dataset_vocabulary():
    assert dataset_vocabulary("argoverse_v2").input_dims == (2, 3)
    assert dataset_vocabulary("nuscenes").input_dims == (2,)
    with pytest.raises(ValueError, match="dataset must be one of"):
        dataset_vocabulary("waymo")
