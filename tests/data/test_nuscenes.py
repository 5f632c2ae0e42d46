"""ScenarioNet reader and its restricted unpickler; real nuScenes frame test."""

from __future__ import annotations

import io
import os
import pickle

import numpy as np
import pytest

from mapdiffusion.data import nuscenes
from mapdiffusion.data.schema import AgentType, ElementClass
from mapdiffusion.geometry import distance_to_polylines


class _Shell:
    """Unpickling this runs ``os.system`` under a plain ``pickle.load``."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


class _Eval:
    def __reduce__(self):
        return (eval, ("1 + 1",))


class _NumpySave:
    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (np.save, (self.path, np.zeros(1)))


def test_restricted_unpickler_refuses_os_system(tmp_path):
    marker = tmp_path / "pwned"
    payload = pickle.dumps({"tracks": _Shell(f"touch {marker}")})
    with pytest.raises(pickle.UnpicklingError, match=r"refusing to unpickle (posix|os|nt)\.system"):
        nuscenes.restricted_load(io.BytesIO(payload))
    assert not marker.exists()
    # the same bytes do run the command under the stock unpickler: the test payload is real
    path = tmp_path / "evil.pkl"
    path.write_bytes(payload)
    with pytest.raises(pickle.UnpicklingError, match="system"):
        nuscenes.read_scenarionet(path)
    assert not marker.exists()


@pytest.mark.parametrize(
    ("payload", "name"),
    [(_Eval(), "builtins.eval"), (_NumpySave("/tmp/x.npy"), "numpy.save")],
)
def test_restricted_unpickler_refuses_dangerous_builtins_and_numpy(payload, name):
    with pytest.raises(pickle.UnpicklingError, match=name.replace(".", r"\.")):
        nuscenes.restricted_load(io.BytesIO(pickle.dumps(payload)))


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_restricted_unpickler_reads_numpy_arrays_and_containers(protocol):
    data = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": [1, 2.5, "x", (True, None)],
        "c": {"d": np.array(["u", "v"]), "e": np.float64(3.5)},
        "f": {1, 2},
        "g": b"bytes",
    }
    out = nuscenes.restricted_load(io.BytesIO(pickle.dumps(data, protocol=protocol)))
    assert np.array_equal(out["a"], data["a"]) and out["a"].dtype == np.float32
    assert out["b"] == data["b"] and out["f"] == data["f"] and out["g"] == b"bytes"
    assert np.array_equal(out["c"]["d"], data["c"]["d"]) and out["c"]["e"] == 3.5


def test_restricted_unpickler_reads_numpy1_module_names():
    raw = pickle.dumps(np.arange(3.0), protocol=2)
    assert b"numpy._core.multiarray" in raw or b"numpy.core.multiarray" in raw
    old = raw.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert np.array_equal(nuscenes.restricted_load(io.BytesIO(old)), np.arange(3.0))


def test_read_scenarionet_synthetic(tmp_path, synth):
    path = synth.write_scenarionet(tmp_path / "sd_nuscenes_v1.0-mini_scene-9999.pkl")
    scene = nuscenes.read_scenarionet(path)
    assert scene.name == "nuscenes:9999"
    assert scene.map.frame == scene.tracks.frame == "nuscenes:global:boston-seaport"
    by_id = dict(
        zip(
            scene.map.element_ids,
            zip(scene.map.elements, scene.map.classes, strict=True),
            strict=True,
        )
    )
    assert set(by_id) == {"lane-1", "line-1", "line-2", "cw-1"}  # STOP_SIGN skipped
    lane, cls = by_id["lane-1"]
    assert cls == ElementClass.CENTERLINE and lane.shape == (11, 2)  # heading column dropped
    assert by_id["line-1"][1] == by_id["line-2"][1] == ElementClass.DIVIDER
    crossing, cls = by_id["cw-1"]
    assert cls == ElementClass.PED_CROSSING and np.allclose(crossing[0], crossing[-1])
    assert crossing.shape == (5, 2)  # the polygon, closed
    tracks = scene.tracks
    assert tracks.track_ids[tracks.ego] == "ego" and tracks.num_steps == 20
    assert np.allclose(tracks.timestamps, np.arange(20) * 0.1)
    car = tracks.index_of("car-1")
    assert tracks.valid[car].sum() == 15 and not tracks.valid[car, :5].any()
    assert np.allclose(tracks.position[car, :5], 0.0)
    assert np.allclose(tracks.size[car], [4.5, 2.0, 1.6])
    assert tracks.type[tracks.index_of("cone-1")] == AgentType.STATIC
    assert np.allclose(tracks.velocity[tracks.ego], [6.0, 0.0])


def test_element_class_of_scenarionet_types():
    assert nuscenes.element_class("ROAD_LINE_SOLID_DOUBLE_YELLOW") == ElementClass.DIVIDER
    assert nuscenes.element_class("ROAD_EDGE_BOUNDARY") == ElementClass.BOUNDARY
    assert nuscenes.element_class("LANE_SURFACE_STREET") == ElementClass.CENTERLINE
    assert nuscenes.element_class("SPEED_BUMP") is None


def test_not_a_scenario_is_refused(tmp_path):
    path = tmp_path / "sd_other.pkl"
    path.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(ValueError, match="not a ScenarioNet scenario"):
        nuscenes.read_scenarionet(path)


def test_track_length_mismatch_is_refused(tmp_path, synth):
    data = synth.scenarionet_dict()
    data["tracks"]["ego"]["state"]["valid"] = np.ones(7)
    path = tmp_path / "sd_x_scene-0001.pkl"
    path.write_bytes(pickle.dumps(data))
    with pytest.raises(ValueError, match="'ego' has 7 steps"):
        nuscenes.read_scenarionet(path)


# ---------------------------------------------------------------- real data


@pytest.mark.realdata
def test_real_pickles_load_through_the_restricted_unpickler(shared_data):
    paths = sorted((shared_data / "nuscenes_mini").glob("sd_*.pkl"))
    assert len(paths) == 6
    for path in paths:
        with open(path, "rb") as f:
            data = nuscenes.restricted_load(f)
        assert data["metadata"]["sdc_id"] in data["tracks"]


@pytest.mark.realdata
@pytest.mark.parametrize("scene_id", ["0061", "0103", "0553", "0655", "0757", "0796"])
def test_frame_nuscenes_ego_follows_a_centerline(real_scenes, scene_id):
    scene = real_scenes[f"nuscenes:{scene_id}"]
    tracks = scene.tracks
    ego = tracks.position[tracks.ego][tracks.valid[tracks.ego]]
    dist = distance_to_polylines(ego, scene.map.of_class(ElementClass.CENTERLINE), 50.0)
    assert np.median(dist) < 1.5, np.median(dist)  # README: 0.1-1.2 m
    assert scene.map.class_counts()[ElementClass.DIVIDER] > 0
    assert 190 <= tracks.num_steps <= 201
