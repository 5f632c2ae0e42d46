"""Validation of MapData, Tracks and Scene; import hygiene of the package."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from mapdiffusion.data.schema import (
    AgentType,
    ElementClass,
    MapData,
    Scene,
    SignalState,
    Tracks,
    TrafficLights,
)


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


# ---------------------------------------------------------------- traffic lights, to_predict, attributes


def _lights(**overrides):
    kwargs = dict(
        lane_ids=["7", "8"],
        state=np.array([[SignalState.STOP, SignalState.GO, SignalState.UNKNOWN], [4, 5, 6]]),
        stop_point=[[1.0, 2.0], [3.0, 4.0]],
    )
    kwargs.update(overrides)
    return TrafficLights(**kwargs)


def test_signal_state_values_are_fixed():
    assert [(s.name, int(s)) for s in SignalState] == [
        ("UNKNOWN", 0),
        ("STOP", 1),
        ("CAUTION", 2),
        ("GO", 3),
        ("ARROW_STOP", 4),
        ("ARROW_CAUTION", 5),
        ("ARROW_GO", 6),
    ]


def test_traffic_lights_convert_and_count():
    lights = _lights(lane_ids=[7, 8])
    assert lights.lane_ids == ("7", "8") and len(lights) == 2 and lights.num_steps == 3
    assert lights.state.dtype == np.int64 and lights.stop_point.dtype == np.float64
    empty = TrafficLights([], np.zeros((0, 5), dtype=int), np.zeros((0, 2)))
    assert len(empty) == 0 and empty.num_steps == 5


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"state": np.zeros((2,), dtype=int)}, r"state must have shape \(2, T\), got \(2,\)"),
        ({"state": np.zeros((3, 3), dtype=int)}, r"state must have shape \(2, T\)"),
        ({"state": np.full((2, 3), 7)}, r"SignalState values .*got \[7\]"),
        ({"state": np.full((2, 3), 1.0)}, "integer array"),
        ({"stop_point": np.zeros((2, 3))}, r"stop_point must have shape \(2, 2\)"),
        ({"stop_point": [[0.0, np.nan], [0.0, 0.0]]}, "stop_point contains NaN"),
        ({"lane_ids": ["7", "7"]}, "lane_ids must be unique"),
    ],
)
def test_traffic_lights_errors_name_the_argument(overrides, match):
    with pytest.raises(ValueError, match=match):
        _lights(**overrides)


def test_tracks_to_predict_defaults_empty_and_is_validated():
    assert _tracks().to_predict == ()
    tracks = _tracks(to_predict=np.array([1, 0]))
    assert tracks.to_predict == (1, 0) and all(type(i) is int for i in tracks.to_predict)
    with pytest.raises(ValueError, match=r"to_predict must hold indices in \[0, 2\), got \[2\]"):
        _tracks(to_predict=[0, 2])
    with pytest.raises(ValueError, match="to_predict must not repeat"):
        _tracks(to_predict=[1, 1])
    with pytest.raises(TypeError, match="to_predict must hold integer"):
        _tracks(to_predict=[0.5])


def test_scene_lights_and_attributes():
    m = MapData([np.zeros((2, 2))], [0], "a", "s")
    plain = Scene(m, _tracks(frame="a"), "n")
    assert plain.traffic_lights is None and plain.attributes == {}
    facts = {"heading_unit": "deg"}
    scene = Scene(m, _tracks(frame="a"), "n", traffic_lights=_lights(), attributes=facts)
    facts["heading_unit"] = "rad"  # a copy is kept
    assert scene.attributes == {"heading_unit": "deg"} and type(scene.attributes) is dict
    assert scene.traffic_lights.num_steps == scene.tracks.num_steps
    with pytest.raises(ValueError, match="traffic_lights must have the tracks' 3 steps, got 4"):
        Scene(m, _tracks(frame="a"), "n", traffic_lights=_lights(state=np.zeros((2, 4), dtype=int)))
    with pytest.raises(TypeError, match="traffic_lights must be a TrafficLights"):
        Scene(m, _tracks(frame="a"), "n", traffic_lights=np.zeros((2, 3)))
    with pytest.raises(TypeError, match="attributes must map str to str"):
        Scene(m, _tracks(frame="a"), "n", attributes={"heading_unit": 1})
    with pytest.raises(TypeError, match="attributes must be a mapping"):
        Scene(m, _tracks(frame="a"), "n", attributes=[("a", "b")])
