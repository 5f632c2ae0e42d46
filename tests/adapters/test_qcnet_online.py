"""Tests of the bridge from an online map (MapTR / StreamMapNet layouts) to QCNet's map fields.

The hand-built scene: straight dividers and boundaries and a square crossing, 9 points each; the
online map (5 points each, so resampled) is the ground truth shifted by ``SHIFT``, some elements
reversed, the crossing started at another corner, in another order, with one ground-truth element
missed and one false positive far from everything. Resampling straight lines and the square at
5 points is exact, so the aligned ground truth is the online map minus ``SHIFT``.
"""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from mapdiffusion.adapters.qcnet import default_diffusion, wrap_map_encoder
from mapdiffusion.adapters.qcnet_online import (
    GT_POINT_VALID,
    GT_POLYGON_VALID,
    online_map_fields,
)
from mapdiffusion.data.errors import DataFormatError
from mapdiffusion.data.layouts import LAYOUT_LABELS, Layout, to_layout
from mapdiffusion.data.schema import ElementClass
from mapdiffusion.models.map_heterodata import map_to_heterodata
from mapdiffusion.models.qcnet_fields import PointType, PolygonType
from mapdiffusion.models.qcnet_map_encoder import QCNetMapEncoder

D, B, X = ElementClass.DIVIDER, ElementClass.BOUNDARY, ElementClass.PED_CROSSING
SHIFT = np.array([0.3, -0.2])
LAYOUTS = [Layout.MAPTR, Layout.STREAMMAPNET]


def line(y: float, x0: float = 0.0, x1: float = 16.0, num: int = 9) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, num), np.full(num, y)], axis=-1)


def square(x0: float, y0: float, side: float, per_side: int) -> np.ndarray:
    """A closed square ring from its lower-left corner, anticlockwise, ``per_side`` segments a side."""
    t = np.linspace(0.0, 1.0, per_side + 1)[:-1]
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], dtype=float) * side + [x0, y0]
    ring = [a + (b - a) * s for a, b in zip(corners[:-1], corners[1:]) for s in t]
    return np.array([*ring, corners[0]])


def ground_truth() -> tuple[np.ndarray, np.ndarray]:
    """Five elements of 9 points; element 4 is the one the online map misses."""
    points = np.stack([line(0.0), line(4.0), line(8.0), square(20.0, 0.0, 4.0, 2), line(-6.0)])
    return points, np.array([D, D, B, X, B])


def online_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The online elements (5 points), their classes and the ground-truth index each came from."""
    ring = square(20.0, 0.0, 4.0, 1)  # the ground-truth square at 5 points
    rolled = np.concatenate([np.roll(ring[:-1], -2, axis=0), np.roll(ring[:-1], -2, axis=0)[:1]])
    elements = [
        rolled + SHIFT,  # crossing, started at the opposite corner
        line(8.0, num=5)[::-1] + SHIFT,  # boundary, reversed
        line(-12.0, 40.0, 56.0, num=5),  # false positive: no ground truth within 5 m
        line(0.0, num=5) + SHIFT,
        line(4.0, num=5)[::-1] + SHIFT,
    ]
    return np.stack(elements), np.array([X, B, D, D, D]), np.array([3, 2, -1, 0, 1])


def as_layout(points, classes, layout) -> dict:
    return to_layout(points, classes, layout).as_dict()


def expected_fields(target: np.ndarray) -> dict[str, np.ndarray]:
    seg = target[:, 1:] - target[:, :-1]
    return {
        "point_position": target[:, :-1].reshape(-1, 2),
        "point_orientation": np.arctan2(seg[..., 1], seg[..., 0]).reshape(-1),
        "polygon_position": target[:, 0],
        "polygon_orientation": np.arctan2(seg[:, 0, 1], seg[:, 0, 0]),
    }


def assert_gt_fields(data, target: np.ndarray) -> None:
    want = expected_fields(target)
    pt, pl = data["map_point"], data["map_polygon"]
    for got, key in (
        (pt.gt_position, "point_position"),
        (pt.gt_orientation, "point_orientation"),
        (pl.gt_position, "polygon_position"),
        (pl.gt_orientation, "polygon_orientation"),
    ):
        np.testing.assert_allclose(got.numpy(), want[key], atol=1e-5, err_msg=key)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_shifted_map_with_a_false_positive_and_a_miss(layout):
    online, classes, source = online_scene()
    gt_points, gt_classes = ground_truth()
    fields = online_map_fields(
        as_layout(online, classes, layout), layout, as_layout(gt_points, gt_classes, layout)
    )
    report = fields.report
    np.testing.assert_array_equal(report.online_to_gt, source)
    np.testing.assert_array_equal(report.missed, [4])
    assert (report.num_matched, report.num_false_positives, report.num_missed) == (4, 1, 1)
    assert report.per_class() == {
        "DIVIDER": {"matched": 2, "false_positives": 1, "missed": 0, "ignored": 0},
        "BOUNDARY": {"matched": 1, "false_positives": 0, "missed": 1, "ignored": 0},
        "PED_CROSSING": {"matched": 1, "false_positives": 0, "missed": 0, "ignored": 0},
    }
    matched = source >= 0
    assert (report.distance[matched] > 0).all()
    assert (report.distance[matched] <= math.hypot(*SHIFT) + 1e-6).all()  # Chamfer <= the shift
    assert np.isinf(report.distance[~matched]).all()
    np.testing.assert_array_equal(fields.classes, classes)

    # gt fields: the aligned ground truth (= online - SHIFT); the false positive keeps its own geometry
    target = online - np.where(matched[:, None, None], SHIFT, 0.0)
    np.testing.assert_allclose(fields.target, target, atol=1e-5)
    assert_gt_fields(fields.data, target)
    data = fields.data
    assert data["map_polygon"].num_nodes == 5 and data["map_point"].num_nodes == 5 * 4
    np.testing.assert_array_equal(data[GT_POLYGON_VALID[0]][GT_POLYGON_VALID[1]].numpy(), matched)
    np.testing.assert_array_equal(data[GT_POINT_VALID[0]][GT_POINT_VALID[1]].numpy(), np.repeat(matched, 4))
    # the online fields are the online polylines, converted as map_to_heterodata converts them
    ref = map_to_heterodata(list(online), [ElementClass(int(c)) for c in classes])
    for node in ("map_point", "map_polygon"):
        for key in ("position", "orientation", "type"):
            torch.testing.assert_close(data[node][key], ref[node][key], msg=f"{node}.{key}")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_identity_gives_gt_fields_equal_to_the_online_fields(layout):
    gt_points, gt_classes = ground_truth()
    prediction = as_layout(gt_points, gt_classes, layout)
    fields = online_map_fields(prediction, layout, prediction)
    assert fields.report.num_matched == 5
    assert fields.report.num_false_positives == fields.report.num_missed == 0
    np.testing.assert_array_equal(fields.report.online_to_gt, np.arange(5))
    for node in ("map_point", "map_polygon"):
        store = fields.data[node]
        torch.testing.assert_close(store.gt_position, store.position, atol=1e-5, rtol=0)
        torch.testing.assert_close(store.gt_orientation, store.orientation, atol=1e-5, rtol=0)
        assert bool(store.gt_valid.all())


@pytest.mark.parametrize("layout", LAYOUTS)
def test_layout_label_ids_are_honoured(layout):
    """Each host id becomes its class: a crossing is a PEDESTRIAN polygon with CROSSWALK points."""
    ids = LAYOUT_LABELS[layout]
    prediction = {
        "vectors": np.stack([line(0.0, num=3), line(4.0, num=3), line(8.0, num=3)]),
        "labels": np.array([ids[X], ids[D], ids[B]]),
    }
    fields = online_map_fields(prediction, layout)
    np.testing.assert_array_equal(fields.classes, [X, D, B])
    pl, pt = fields.data["map_polygon"], fields.data["map_point"]
    assert pl.type.tolist() == [PolygonType.PEDESTRIAN, PolygonType.VEHICLE, PolygonType.VEHICLE]
    assert pt.type.tolist() == [PointType.CROSSWALK] * 2 + [PointType.DASHED_WHITE] * 2 + [PointType.NONE] * 2
    assert fields.report is None and fields.target is None
    assert "gt_position" not in pt and "gt_valid" not in pl


def test_the_two_layouts_read_the_same_ids_differently():
    prediction = {"vectors": np.stack([line(0.0, num=3)]), "labels": np.array([0])}
    assert online_map_fields(prediction, "maptr").classes.tolist() == [D]
    assert online_map_fields(prediction, "streammapnet").classes.tolist() == [X]


def test_min_score_and_ground_truth_objects_with_masks_and_centerlines():
    online, classes, _ = online_scene()
    prediction = to_layout(online, classes, "maptr", scores=np.array([0.9, 0.2, 0.8, 0.9, 0.9])).as_dict()
    gt_points, gt_classes = ground_truth()
    # a MapPatch-like ground truth: a padded slot first, a centerline last
    points = np.concatenate([np.full((1, 9, 2), np.nan), gt_points, line(2.0)[None]])
    gt = SimpleNamespace(
        points=points,
        classes=np.array([0, *gt_classes, ElementClass.CENTERLINE]),
        mask=np.array([False] + [True] * 6),
    )
    fields = online_map_fields(prediction, "maptr", gt, min_score=0.5)
    np.testing.assert_array_equal(fields.kept, [0, 2, 3, 4])  # the boundary (score 0.2) is left out
    np.testing.assert_allclose(fields.scores, [0.9, 0.8, 0.9, 0.9])
    report = fields.report
    np.testing.assert_array_equal(report.online_to_gt, [4, -1, 1, 2])  # indices as given (slot 0 padded)
    np.testing.assert_array_equal(report.missed, [3, 5])  # the left-out boundary's element is missed
    np.testing.assert_array_equal(report.ignored, [6])
    assert report.per_class()["CENTERLINE"] == {"matched": 0, "false_positives": 0, "missed": 0, "ignored": 1}
    assert fields.data["map_polygon"].num_nodes == 4


def test_an_empty_online_map_misses_everything():
    gt_points, gt_classes = ground_truth()
    prediction = {"vectors": np.zeros((0, 5, 2)), "labels": np.zeros(0, np.int64)}
    fields = online_map_fields(prediction, "maptr", as_layout(gt_points, gt_classes, "maptr"))
    assert fields.data["map_polygon"].num_nodes == 0
    assert fields.report.num_missed == 5 and fields.report.num_matched == 0


@pytest.mark.parametrize("which", ["centerlines only", "empty"])
def test_a_ground_truth_with_nothing_to_match(which):
    online, classes, _ = online_scene()
    if which == "empty":
        gt = {"vectors": np.zeros((0, 9, 2)), "labels": np.zeros(0, np.int64)}
    else:
        gt = SimpleNamespace(points=np.stack([line(0.0), line(4.0)]), classes=np.array([3, 3]))
    fields = online_map_fields(as_layout(online, classes, "maptr"), "maptr", gt)
    report = fields.report
    assert report.num_false_positives == 5 and report.num_matched == report.num_missed == 0
    assert report.num_ignored == (2 if which != "empty" else 0)
    assert not bool(fields.data["map_point"].gt_valid.any())
    np.testing.assert_array_equal(fields.target, fields.points)  # their own geometry


def _tiny_encoder() -> QCNetMapEncoder:
    torch.manual_seed(0)
    return QCNetMapEncoder(
        "argoverse_v2",
        input_dim=2,
        hidden_dim=16,
        num_historical_steps=1,
        pl2pl_radius=20.0,
        num_freq_bands=4,
        num_layers=1,
        num_heads=2,
        head_dim=8,
        dropout=0.0,
    )


def test_fields_batch_and_train_the_adapter():
    """The fields collate, run through a wrapped encoder and give a finite diffusion loss."""
    online, classes, _ = online_scene()
    gt_points, gt_classes = ground_truth()
    graphs = [
        online_map_fields(
            as_layout(online + k, classes, "maptr"), "maptr", as_layout(gt_points + k, gt_classes, "maptr")
        ).data
        for k in range(2)
    ]
    batch = Batch.from_data_list(graphs)
    assert batch["map_point"].gt_valid.shape == (40,)
    encoder, stages = _tiny_encoder(), ("cart", "pt2pl", "pl2pl")
    small = dict(hidden_dim=16, depth=1, num_heads=2)
    handle = wrap_map_encoder(encoder, {s: default_diffusion(s, 2, **small) for s in stages}, stages=stages)
    out = encoder(batch)
    assert torch.isfinite(out["x_pl"]).all()
    loss = handle.diffusion_loss(batch, torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)
    loss.backward()
    handle.remove()


@pytest.mark.parametrize(
    "prediction, ground_truth, kwargs, error, words",
    [
        ({"vectors": np.zeros((2, 5, 3)), "labels": [0, 0]}, None, {}, DataFormatError, "vectors"),
        ({"vectors": np.zeros((2, 5, 2)), "labels": [0, 7]}, None, {}, DataFormatError, "labels"),
        ({"vectors": np.zeros((2, 5, 2)), "labels": [0]}, None, {}, DataFormatError, "labels"),
        ({"labels": [0]}, None, {}, DataFormatError, "vectors"),
        ({"vectors": np.zeros((1, 1, 2)), "labels": [0]}, None, {}, ValueError, "P >= 2"),
        (
            {"vectors": np.zeros((1, 5, 2)), "labels": [0]},
            None,
            {"max_distance": 0.0},
            ValueError,
            "max_distance",
        ),
        (
            {"vectors": np.zeros((1, 5, 2)), "labels": [0]},
            None,
            {"min_score": math.nan},
            ValueError,
            "min_score",
        ),
        ({"vectors": np.zeros((1, 5, 2)), "labels": [0]}, [1, 2], {}, TypeError, "ground_truth"),
        (
            {"vectors": np.zeros((1, 5, 2)), "labels": [0]},
            {"vectors": np.zeros((1, 5, 2)), "labels": [9]},
            {},
            DataFormatError,
            "ground_truth: field 'labels'",
        ),
        (
            {"vectors": np.zeros((1, 5, 2)), "labels": [0]},
            SimpleNamespace(points=np.zeros((2, 5, 2)), classes=np.array([0])),
            {},
            ValueError,
            "ground_truth.classes",
        ),
        (
            {"vectors": np.zeros((1, 5, 2)), "labels": [0]},
            SimpleNamespace(points=np.zeros((1, 5, 2)), classes=np.array([8])),
            {},
            ValueError,
            "ground_truth.classes",
        ),
        (
            {"vectors": np.zeros((1, 5, 2)), "labels": [0]},
            SimpleNamespace(points=np.zeros((1, 5, 3)), classes=np.array([0])),
            {},
            ValueError,
            "ground_truth.points[0]",
        ),
        (
            {"vectors": np.zeros((1, 5, 2)), "labels": [0]},
            SimpleNamespace(points=np.zeros((1, 5, 2)), classes=np.array([0]), mask=np.array([1])),
            {},
            ValueError,
            "ground_truth.mask",
        ),
    ],
)
def test_bad_input_names_the_argument(prediction, ground_truth, kwargs, error, words):
    with pytest.raises(error, match=re.escape(words)):
        online_map_fields(prediction, "maptr", ground_truth, **kwargs)


def test_unknown_layout():
    with pytest.raises(ValueError, match="mapnet"):
        online_map_fields({"vectors": np.zeros((1, 5, 2)), "labels": [0]}, "mapnet")


def test_diffusion_loss_leaves_out_rows_without_ground_truth():
    """Moving a false positive's placeholder target changes nothing; with no valid row the loss is 0."""
    online, classes, _ = online_scene()
    gt_points, gt_classes = ground_truth()
    data = online_map_fields(
        as_layout(online, classes, "maptr"), "maptr", as_layout(gt_points, gt_classes, "maptr")
    ).data
    encoder, stages = _tiny_encoder(), ("cart", "pt2pl", "pl2pl")
    handle = wrap_map_encoder(
        encoder,
        {s: default_diffusion(s, 2, hidden_dim=16, depth=1, num_heads=2) for s in stages},
        stages=stages,
    )
    fp_points = ~data["map_point"].gt_valid
    fp_polygons = ~data["map_polygon"].gt_valid
    assert fp_points.any() and fp_polygons.any()

    def loss(d):
        return handle.diffusion_loss(d, torch.Generator().manual_seed(0))

    base = loss(data)
    moved = data.clone()
    moved["map_point"].gt_position = moved["map_point"].gt_position + 5.0 * fp_points[:, None]
    moved["map_polygon"].gt_position = moved["map_polygon"].gt_position + 5.0 * fp_polygons[:, None]
    assert torch.equal(loss(moved), base)
    blind = data.clone()
    blind["map_point"].gt_valid = torch.zeros_like(blind["map_point"].gt_valid)
    blind["map_polygon"].gt_valid = torch.zeros_like(blind["map_polygon"].gt_valid)
    assert float(loss(blind)) == 0.0 and float(base) > 0.0
    handle.remove()
