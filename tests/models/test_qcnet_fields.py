"""Tests of QCNet's map-graph definitions: segment fields, sub-polylines, anchors, one home for all.

The reference lanes are built the way upstream's ``ArgoverseV2Dataset.get_map_features`` builds
them (left boundary, right boundary and centerline points, in that order, each polyline's last
vertex dropped), written out by hand in numpy here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mapdiffusion.models import qcnet_fields
from mapdiffusion.models.map_heterodata import map_to_heterodata
from mapdiffusion.models.qcnet_fields import (
    PT2PL,
    PointSide,
    point_successors,
    polygon_anchors,
    segment_magnitude,
    segment_orientation,
)


def upstream_lanes(lanes):
    """Points and pt2pl edges of lanes ``(left, right, center)`` laid out as upstream does."""
    side, polygon, starts = [], [], []
    for n, lines in enumerate(lanes):
        for code, line in zip((PointSide.LEFT, PointSide.RIGHT, PointSide.CENTER), lines):
            starts += list(line[:-1])
            side += [int(code)] * (len(line) - 1)
            polygon += [n] * (len(line) - 1)
    point = torch.arange(len(side))
    return point, torch.tensor(polygon), torch.tensor(side), np.array(starts)


def test_segment_fields_by_hand():
    v = torch.tensor([[3.0, 4.0, 1.0], [0.0, -2.0, 0.5], [-1.0, 0.0, 0.0]])
    torch.testing.assert_close(segment_magnitude(v), torch.tensor([5.0, 2.0, 1.0]))  # planar
    torch.testing.assert_close(
        segment_orientation(v), torch.tensor([math.atan2(4, 3), -math.pi / 2, math.pi])
    )


def test_successors_follow_each_sub_polyline_and_stop_at_its_end():
    left = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]])
    right = np.array([[0.0, -1.0], [2.0, -1.0]])
    center = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    point, polygon, side, _ = upstream_lanes([(left, right, center), (center, left, right)])
    # lane 0: left 0,1 | right 2 | center 3,4,5; lane 1: left 6,7,8 | right 9,10 | center 11
    expected = [1, -1, -1, 4, 5, -1, 7, 8, -1, 10, -1, -1]
    perm = torch.randperm(point.numel(), generator=torch.Generator().manual_seed(0))
    got = point_successors(point[perm], polygon[perm], side[perm], num_points=13)
    assert got.tolist() == expected + [-1]  # point 12 is in no polygon
    # without sides, a polygon is one polyline
    assert point_successors(point, polygon, None, 12).tolist() == [1, 2, 3, 4, 5, -1, 7, 8, 9, 10, 11, -1]


def test_anchor_is_the_first_center_point_else_the_first_point():
    line = np.zeros((3, 2))
    point, polygon, side, _ = upstream_lanes([(line, line, line)] * 2)
    side[10:] = int(PointSide.RIGHT)  # lane 1 has no centerline point left
    perm = torch.randperm(point.numel(), generator=torch.Generator().manual_seed(1))
    anchors = polygon_anchors(point[perm], polygon[perm], side[perm], num_polygons=3)
    assert anchors.tolist() == [4, 6, -1]  # lane 0: its centre starts at point 4; lane 2: empty
    assert polygon_anchors(point, polygon, None, 2).tolist() == [0, 6]


def test_map_to_heterodata_follows_the_definitions():
    """The builder's fields are the definitions; the polygon's pose is its anchor's."""
    rng = np.random.default_rng(0)
    lines = [np.cumsum(rng.normal(size=(k, 3)), axis=0) for k in (2, 4, 5)]
    data = map_to_heterodata(lines, [0, 3, 2])
    pt, pl = data["map_point"], data["map_polygon"]
    starts = np.concatenate([a[:-1] for a in lines])
    vectors = np.concatenate([a[1:] - a[:-1] for a in lines])
    torch.testing.assert_close(pt.position, torch.tensor(starts, dtype=torch.float32))
    torch.testing.assert_close(pt.magnitude, torch.tensor(np.hypot(vectors[:, 0], vectors[:, 1])).float())
    torch.testing.assert_close(pt.orientation, torch.tensor(np.arctan2(vectors[:, 1], vectors[:, 0])).float())
    torch.testing.assert_close(pt.height, torch.tensor(vectors[:, 2]).float())
    src, dst = data[PT2PL].edge_index
    anchor = polygon_anchors(src, dst, pt.side[src], pl.num_nodes)
    assert torch.equal(pl.position, pt.position[anchor])
    assert torch.equal(pl.orientation, pt.orientation[anchor])
    assert torch.equal(pl.height, pt.height[anchor])


@pytest.mark.parametrize(
    ("module", "names"),
    [
        ("mapdiffusion.models.angles", ["wrap_angle", "angle_between_2d_vectors"]),
        ("mapdiffusion.models.qcnet_vocab", ["PointType", "PolygonType", "PointSide", "dataset_vocabulary"]),
        ("mapdiffusion.models.qcnet_map_encoder", ["relative_descriptors", "PT2PL", "PL2PL"]),
        ("mapdiffusion.models.map_heterodata", ["PT2PL", "PL2PL", "PolygonToPolygonType"]),
        ("mapdiffusion.models", ["relative_descriptors", "wrap_angle", "PolygonToPolygonType"]),
        ("mapdiffusion.adapters.qcnet_ground_truth", ["PT2PL"]),
        ("mapdiffusion.adapters.qcnet_relations", ["relative_descriptors", "wrap_angle", "PL2PL"]),
    ],
)
def test_every_user_imports_the_one_definition(module, names):
    import importlib

    mod = importlib.import_module(module)
    for name in names:
        assert getattr(mod, name) is getattr(qcnet_fields, name), (module, name)
