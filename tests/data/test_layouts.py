"""MapTR / StreamMapNet layout converters."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.data.layouts import CenterlinePolicy, Layout, from_layout, to_layout
from mapdiffusion.data.schema import ElementClass as E

CLASSES = np.array([E.DIVIDER, E.PED_CROSSING, E.BOUNDARY, E.CENTERLINE, E.DIVIDER])


@pytest.fixture
def points():
    return np.random.default_rng(0).normal(size=(5, 20, 2)).astype(np.float32)


@pytest.mark.parametrize(
    ("layout", "labels"),
    [(Layout.MAPTR, [0, 1, 2, 0]), (Layout.STREAMMAPNET, [1, 0, 2, 1])],
)
def test_labels_and_round_trip(points, layout, labels):
    scores = np.linspace(0.1, 0.9, 5)
    out = to_layout(points, CLASSES, layout, scores=scores, centerlines="drop")
    assert out.labels.tolist() == labels and out.num_dropped_centerlines == 1
    keep = CLASSES != E.CENTERLINE
    assert np.array_equal(out.vectors, points[keep])
    assert np.allclose(out.scores, scores[keep])
    back = from_layout(out.as_dict(), layout)
    assert back.classes.tolist() == CLASSES[keep].tolist()
    assert np.array_equal(back.points, points[keep]) and np.allclose(back.scores, scores[keep])


def test_centerlines_raise_by_default(points):
    with pytest.raises(ValueError, match="1 centerline elements have no label in the maptr"):
        to_layout(points, CLASSES, "maptr")
    masked = CLASSES != E.CENTERLINE  # masked-out centerlines do not count
    out = to_layout(points, CLASSES, "maptr", mask=masked, centerlines=CenterlinePolicy.RAISE)
    assert len(out.labels) == 4 and out.num_dropped_centerlines == 0


def test_maptr_key_names_and_tensors(points):
    torch = pytest.importorskip("torch")
    pred = {
        "pts_3d": torch.from_numpy(points[:2]),
        "labels_3d": torch.tensor([2, 1]),
        "scores_3d": torch.tensor([0.5, 0.25]),
    }
    out = from_layout(pred, Layout.MAPTR)
    assert out.classes.tolist() == [E.BOUNDARY, E.PED_CROSSING]
    assert np.allclose(out.scores, [0.5, 0.25]) and out.mask.all()
    assert np.allclose(from_layout({"vectors": points[:1], "labels": [0]}, "maptr").scores, 1.0)


def test_bad_predictions_are_refused(points):
    with pytest.raises(ValueError, match=r"labels \[3\] are not streammapnet ids"):
        from_layout({"vectors": points[:1], "labels": [3]}, "streammapnet")
    with pytest.raises(KeyError, match="labels"):
        from_layout({"vectors": points}, "maptr")
    with pytest.raises(ValueError, match="labels and scores must have shape"):
        from_layout({"vectors": points, "labels": [0, 1]}, "maptr")
    with pytest.raises(ValueError, match=r"points must have shape \(N, P, 2\)"):
        to_layout(points[0], CLASSES, "maptr")
    with pytest.raises(ValueError, match="is not a valid Layout"):
        to_layout(points, CLASSES, "vectormapnet")
