"""Tests of map_to_heterodata: fields by hand, edge types, batching, errors."""

from __future__ import annotations

import enum
import math

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from mapdiffusion.models.map_heterodata import PL2PL, PT2PL, ElementEncoding, map_to_heterodata
from mapdiffusion.models.qcnet_vocab import (
    ElementType,
    PointSide,
    PointType,
    PolygonIsIntersection,
    PolygonToPolygonType,
    PolygonType,
)


class ElementClass(enum.IntEnum):  # stands in for mapdiffusion.data's enum
    DIVIDER = 0
    BOUNDARY = 1
    PED_CROSSING = 2
    CENTERLINE = 3


def test_fields_by_hand():
    data = map_to_heterodata(
        [np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]]), np.array([[1.0, 1.0], [0.0, 1.0]])],
        ["centerline", 2],
    )
    pl, pt = data["map_polygon"], data["map_point"]
    assert pl.num_nodes == 2 and pt.num_nodes == 3
    torch.testing.assert_close(pl.position, torch.tensor([[0.0, 0.0], [1.0, 1.0]]))
    torch.testing.assert_close(pl.orientation, torch.tensor([math.atan2(4, 3), math.pi]))
    assert pl.type.tolist() == [PolygonType.VEHICLE, PolygonType.PEDESTRIAN]
    assert pl.is_intersection.tolist() == [PolygonIsIntersection.NONE] * 2
    assert pl.type.dtype == pt.type.dtype == pt.side.dtype == torch.uint8
    torch.testing.assert_close(pt.position, torch.tensor([[0.0, 0.0], [3.0, 4.0], [1.0, 1.0]]))
    torch.testing.assert_close(pt.orientation, torch.tensor([math.atan2(4, 3), math.pi / 2, math.pi]))
    torch.testing.assert_close(pt.magnitude, torch.tensor([5.0, 6.0, 1.0]))
    assert pt.type.tolist() == [PointType.CENTERLINE] * 2 + [PointType.CROSSWALK]
    assert pt.side.tolist() == [PointSide.CENTER] * 3
    assert data[PT2PL].edge_index.tolist() == [[0, 1, 2], [0, 0, 1]]
    assert data[PL2PL].edge_index.shape == (2, 0) and data[PL2PL].type.dtype == torch.uint8
    assert "height" not in pl and "height" not in pt


def test_class_inputs_ints_names_enums_and_custom_names():
    lines = [np.array([[0.0, 0.0], [1.0, 0.0]])] * 3
    a = map_to_heterodata(lines, [ElementClass.DIVIDER, "Boundary", 3])
    assert a["map_point"].type.tolist() == [
        PointType.DASHED_WHITE,
        PointType.NONE,
        PointType.CENTERLINE,
    ]
    b = map_to_heterodata(lines, [0, 1, 0], class_names=["CENTERLINE", "PED_CROSSING"])
    assert b["map_polygon"].type.tolist() == [0, 3, 0]
    c = map_to_heterodata(lines, [0, 1, 2], dataset="nuscenes")
    assert (
        c["map_polygon"].type.tolist()
        == c["map_point"].type.tolist()
        == [ElementType.DIVIDER, ElementType.BOUNDARY, ElementType.PED_CROSSING]
    )
    d = map_to_heterodata(lines[:1], ["divider"], encodings={"DIVIDER": ElementEncoding(1, 5, 0, 1)})
    assert (
        d["map_polygon"].type.item(),
        d["map_point"].type.item(),
        d["map_point"].side.item(),
        d["map_polygon"].is_intersection.item(),
    ) == (1, 5, 0, 1)


def test_edge_types_follow_upstream_convention():
    lines = [np.array([[float(i), 0.0], [i + 1.0, 0.0]]) for i in range(4)]
    data = map_to_heterodata(
        lines,
        [3] * 4,
        successors=[(0, 1), (1, 2)],
        left_neighbors=[(2, 3)],
        right_neighbors=[(3, 2)],
    )
    P, S, L, R = (int(PolygonToPolygonType[n]) for n in ("PRED", "SUCC", "LEFT", "RIGHT"))
    got = list(zip(*data[PL2PL].edge_index.tolist(), data[PL2PL].type.tolist(), strict=True))
    # grouped by target polygon, then PRED, SUCC, LEFT, RIGHT — upstream's construction order
    assert got == [(1, 0, S), (0, 1, P), (2, 1, S), (1, 2, P), (3, 2, L), (2, 3, R)]
    assert data[PL2PL].edge_index.dtype == torch.long


def test_three_d_heights():
    data = map_to_heterodata([np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.5], [2.0, 0.0, 1.0]])], [3])
    assert data["map_polygon"].position.shape == (1, 3)
    torch.testing.assert_close(data["map_polygon"].height, torch.tensor([0.5]))
    torch.testing.assert_close(data["map_point"].height, torch.tensor([0.5, -0.5]))
    torch.testing.assert_close(data["map_point"].magnitude, torch.tensor([1.0, 1.0]))  # planar


def test_empty_map():
    data = map_to_heterodata([], [])
    assert data["map_polygon"].num_nodes == 0 and data["map_point"].num_nodes == 0
    assert data["map_polygon"].position.shape == (0, 2) and data["map_point"].position.shape == (
        0,
        2,
    )
    assert data[PT2PL].edge_index.shape == (2, 0) and data[PL2PL].edge_index.shape == (2, 0)


def test_batching_offsets_edges_per_node_type():
    one = map_to_heterodata([np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])] * 2, [3, 3], successors=[(0, 1)])
    empty = map_to_heterodata([], [])
    two = map_to_heterodata([np.array([[0.0, 0.0], [0.0, 1.0]])] * 3, [0, 1, 2], successors=[(1, 2)])
    batch = Batch.from_data_list([one, empty, two])
    assert batch["map_polygon"].batch.tolist() == [0, 0, 2, 2, 2]
    assert batch["map_point"].batch.tolist() == [0, 0, 0, 0, 2, 2, 2]
    assert batch[PT2PL].edge_index.tolist() == [[0, 1, 2, 3, 4, 5, 6], [0, 0, 1, 1, 2, 3, 4]]
    assert batch[PL2PL].edge_index.tolist() == [[1, 0, 4, 3], [0, 1, 3, 4]]
    assert batch[PL2PL].type.tolist() == one[PL2PL].type.tolist() + two[PL2PL].type.tolist()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(polylines=[np.zeros((2, 2))], classes=[]), "same length"),
        (dict(polylines=[np.zeros((1, 2))], classes=[0]), r"\(K, 2\) or \(K, 3\)"),
        (dict(polylines=[np.zeros((2, 4))], classes=[0]), r"\(K, 2\) or \(K, 3\)"),
        (dict(polylines=[np.zeros((2, 2)), np.zeros((2, 3))], classes=[0, 0]), "coordinate count"),
        (dict(polylines=[np.zeros((2, 2))], classes=["lane"]), "no encoding"),
        (dict(polylines=[np.zeros((2, 2))], classes=[7]), "outside class_names"),
        (dict(polylines=[np.zeros((2, 2))], classes=[0], successors=[(0, 1)]), "successors"),
        (dict(polylines=[np.zeros((2, 2))], classes=[0], dataset="waymo"), "dataset"),
    ],
)
def test_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        map_to_heterodata(**kwargs)


def test_tensor_polylines_stay_differentiable():
    from mapdiffusion.models.qcnet_map_encoder import QCNetMapEncoder

    torch.manual_seed(0)
    lines = [torch.randn(4, 2, dtype=torch.float64, requires_grad=True) for _ in range(3)]
    data = map_to_heterodata(lines, [0, 3, 2], successors=[(0, 1)])
    assert data["map_point"].position.dtype == torch.float32
    assert data["map_point"].magnitude.requires_grad
    model = QCNetMapEncoder("argoverse_v2", 2, 8, 2, 20.0, 2, 1, 2, 4, 0.0)
    model(data)["x_pl"].sum().backward()
    for line in lines:
        assert line.grad is not None and torch.isfinite(line.grad).all() and line.grad.abs().sum() > 0
