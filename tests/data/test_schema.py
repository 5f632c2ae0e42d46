"""Validation of MapData, Tracks and Scene; import hygiene of the package."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from mapdiffusion.data.schema import AgentType, ElementClass, MapData, Scene, Tracks


def _tracks(**overrides):
    a, t = 2, 3
    kwargs = dict(
        timestamps=np.arange(t) * 0.1,
        position=np.zeros((a, t, 2)),
        heading=np.zeros((a, t)),
        velocity=np.zeros((a, t, 2)),
        valid=np.ones((a, t), dtype=bool),
        type=[AgentType.VEHICLE, AgentType.PEDESTRIAN],
        size=np.ones((a, 3)),
        track_ids=["x", "y"],
        frame="f",
        ego=0,
    )
    kwargs.update(overrides)
    return Tracks(**kwargs)


def test_map_data_converts_and_counts():
    m = MapData([[[0, 0], [1, 1]], np.zeros((3, 2))], [0, ElementClass.CENTERLINE], "f", "src")
    assert m.classes == (ElementClass.DIVIDER, ElementClass.CENTERLINE)
    assert m.elements[0].dtype == np.float64 and len(m) == 2
    assert m.class_counts()[ElementClass.BOUNDARY] == 0
    assert len(m.of_class(ElementClass.CENTERLINE)) == 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"elements": [np.zeros((1, 2))]}, r"elements\[0\] must have shape \(K, 2\) with K >= 2"),
        ({"elements": [np.zeros((2, 3))]}, r"got \(2, 3\)"),
        ({"elements": [np.array([[0, 0], [np.nan, 1]])]}, "NaN"),
        ({"classes": []}, "one entry per element"),
        ({"drivable_areas": [np.zeros((2, 2))]}, r"drivable_areas\[0\]"),
        ({"element_ids": ["a", "b"]}, "element_ids"),
        ({"frame": ""}, "frame"),
    ],
)
def test_map_data_errors_name_the_argument(kwargs, match):
    base = dict(elements=[np.zeros((2, 2))], classes=[0], frame="f", source="s")
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        MapData(**base)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"position": np.zeros((2, 4, 2))}, r"position must have shape \(A, 3, 2\)"),
        ({"heading": np.zeros((2, 4))}, r"heading must have shape \(2, 3\)"),
        ({"valid": np.ones((2, 3))}, "valid must be a bool array"),
        ({"type": [0, 99]}, "AgentType"),
        ({"size": np.ones((2, 4))}, "size must have shape"),
        ({"track_ids": ["x", "x"]}, "unique"),
        ({"ego": 5}, "ego must be None or an index"),
        ({"timestamps": np.array([0.0, 0.2, 0.1])}, "strictly increasing"),
    ],
)
def test_tracks_errors_name_the_argument(overrides, match):
    with pytest.raises(ValueError, match=match):
        _tracks(**overrides)


def test_tracks_helpers():
    tracks = _tracks(velocity=np.full((2, 3, 2), [3.0, 4.0]))
    assert tracks.num_agents == 2 and tracks.num_steps == 3
    assert np.allclose(tracks.speed, 5.0)
    assert tracks.index_of("y") == 1
    with pytest.raises(KeyError, match="no track"):
        tracks.index_of("z")


def test_scene_requires_one_frame():
    m = MapData([np.zeros((2, 2))], [0], "a", "s")
    with pytest.raises(ValueError, match="share a frame"):
        Scene(m, _tracks(frame="b"), "n")
    assert Scene(m, _tracks(frame="a"), "n").name == "n"


def test_importing_the_package_is_cheap():
    code = (
        "import sys, mapdiffusion.data; "
        "print(sorted(m for m in ('pyarrow', 'matplotlib', 'torch_geometric') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
