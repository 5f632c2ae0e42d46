"""Waymo Open Motion JSON reader: both writer generations, the heading-unit detector, bad input,
and every real scene."""

from __future__ import annotations

import gzip
import json
import logging
import math
from collections import Counter

import numpy as np
import pytest

from mapdiffusion.data.schema import AgentType, ElementClass, SignalState, TrafficLights
from mapdiffusion.data.womd import WomdFormatError, heading_unit, read_womd, scene_name, wrap_angle
from mapdiffusion.geometry import distance_to_polylines

STEM = "tfrecord-00007-of-00150_1234"


def _angle_error(a, b):
    return np.abs(wrap_angle(np.asarray(a) - np.asarray(b)))


@pytest.fixture(params=["new", "old"])
def generation(request):
    return request.param


def _read(tmp_path, synth, data, suffix=".json.gz"):
    return read_womd(synth.write_womd(tmp_path / f"{STEM}{suffix}", data))


def test_scene_name_strips_json_and_gz():
    assert scene_name("/a/tfrecord-00000-of-00150_238786b3cccc4a0e.json.gz") == (
        "womd:tfrecord-00000-of-00150_238786b3cccc4a0e"
    )
    assert scene_name("b/x_1.json") == "womd:x_1"


def test_new_generation_round_trip(tmp_path, synth):
    scene = _read(tmp_path, synth, synth.womd_dict("new"))
    assert scene.name == f"womd:{STEM}"
    assert scene.map.frame == scene.tracks.frame == "womd:feedc0ffee123456"  # the scenario id
    assert scene.attributes == {"heading_unit": "rad"}
    classes = dict(zip(scene.map.element_ids, scene.map.classes, strict=True))
    assert classes == {
        "100": ElementClass.CENTERLINE,
        "200": ElementClass.CENTERLINE,
        "300": ElementClass.DIVIDER,
        "400": ElementClass.BOUNDARY,
        "401": ElementClass.BOUNDARY,
        "500": ElementClass.PED_CROSSING,
        "501": ElementClass.PED_CROSSING,
    }
    elements = dict(zip(scene.map.element_ids, scene.map.elements, strict=True))
    xs = np.linspace(0.0, 200.0, 41)
    assert np.array_equal(elements["100"], np.stack([xs, np.full(41, 1.75)], -1))  # z dropped
    assert np.array_equal(elements["500"], [[50, 0], [54, 0], [54, 7], [50, 7], [50, 0]])  # closed
    assert len(elements["501"]) == 5  # already closed: not closed twice

    tracks = scene.tracks
    assert tracks.track_ids == tuple(str(1000 + k) for k in range(6))
    assert tracks.ego == 0 and tracks.to_predict == (1, 4)
    assert np.allclose(tracks.timestamps, np.arange(91) * 0.1)
    assert tracks.type.tolist() == [
        AgentType.VEHICLE,
        AgentType.VEHICLE,
        AgentType.VEHICLE,
        AgentType.PEDESTRIAN,
        AgentType.CYCLIST,
        AgentType.OTHER,
    ]
    assert np.array_equal(tracks.size, [[4.5 + k, 2.0, 1.5] for k in range(6)])
    for k, name in enumerate(synth.WOMD_AGENTS):
        true = synth.womd_agent_arrays(name)
        assert np.array_equal(tracks.valid[k], true["valid"]), name
        assert np.allclose(tracks.position[k], true["position"], atol=1e-9), name
        assert np.allclose(tracks.velocity[k], true["velocity"], atol=1e-9), name
        assert (_angle_error(tracks.heading[k], true["heading"]) < 1e-9).all(), name

    lights = scene.traffic_lights
    assert lights.lane_ids == ("100", "200") and lights.num_steps == 91
    S = SignalState
    assert lights.state[0].tolist() == [S.STOP] * 20 + [S.GO] * 30 + [S.CAUTION] * 10 + [S.UNKNOWN] * 31
    assert lights.state[1, :3].tolist() == [S.ARROW_STOP, S.ARROW_CAUTION, S.ARROW_GO]
    assert (lights.state[1, 3:90] == S.UNKNOWN).all() and lights.state[1, 90] == S.GO  # at its time_index
    # the median of the listed points, which scatter by 1 cm in x
    assert np.allclose(lights.stop_point, [[95.0, 1.75], [98.0, 5.25]], atol=1e-12)


def test_old_generation_round_trip_in_degrees(tmp_path, synth):
    data = synth.womd_dict("old")
    assert max(abs(h) for o in data["objects"] for h in o["heading"] if h != synth.WOMD_FILLER) > 500
    scene = _read(tmp_path, synth, data)
    assert scene.attributes == {"heading_unit": "deg"}
    assert scene.map.frame == f"womd:{STEM}"  # no scenario id: the file's stem
    assert scene.map.element_ids == ("0", "1", "2", "3", "4", "5", "6")  # no road ids: indices
    tracks = scene.tracks
    assert tracks.ego is None and tracks.to_predict == ()
    assert tracks.track_ids == ("0", "1", "2", "3", "4", "5")
    assert np.isnan(tracks.size[:, 2]).all() and np.array_equal(tracks.size[:, 0], 4.5 + np.arange(6))
    for k, name in enumerate(synth.WOMD_AGENTS):
        true = synth.womd_agent_arrays(name)
        assert np.array_equal(tracks.valid[k], true["valid"]), name
        assert np.allclose(tracks.position[k], true["position"], atol=1e-9), name
        assert (_angle_error(tracks.heading[k], true["heading"]) < 1e-9).all(), name
    lights = scene.traffic_lights
    assert isinstance(lights, TrafficLights) and len(lights) == 0 and lights.num_steps == 91


def test_headings_are_radians_wrapped_to_half_open_pi(tmp_path, synth, generation):
    heading = _read(tmp_path, synth, synth.womd_dict(generation)).tracks.heading
    assert (heading > -math.pi).all() and (heading <= math.pi).all()
    assert wrap_angle(np.array([-math.pi, math.pi, 3 * math.pi, 0.5]))[:3].tolist() == [math.pi] * 3


def test_filler_never_leaks(tmp_path, synth, generation):
    data = synth.womd_dict(generation)
    raw = [p["x"] for o in data["objects"] for p in o["position"]]
    assert synth.WOMD_FILLER in raw  # the file does hold filler ...
    data["objects"][1]["position"][0] = {"x": float("nan"), "y": float("inf")}  # ... of every kind
    data["objects"][1]["heading"][0] = float("nan")
    tracks = _read(tmp_path, synth, data).tracks
    for values in (tracks.position, tracks.velocity, tracks.heading):
        assert np.isfinite(values).all()
        assert np.abs(values).max() < 1000  # -10000 never read
        assert (values[~tracks.valid] == 0).all()  # zeros where invalid
    crossing = list(synth.WOMD_AGENTS).index("crossing")
    assert not tracks.valid[crossing, 60:].any()  # the filler-0 agent is masked, not valid at 0


def test_json_and_json_gz_read_the_same(tmp_path, synth):
    data = synth.womd_dict("new")
    a = read_womd(synth.write_womd(tmp_path / "a" / f"{STEM}.json.gz", data))
    b = read_womd(synth.write_womd(tmp_path / "b" / f"{STEM}.json", data))
    assert a.name == b.name == f"womd:{STEM}"
    assert np.array_equal(a.tracks.position, b.tracks.position)
    assert all(np.array_equal(x, y) for x, y in zip(a.map.elements, b.map.elements, strict=True))
    assert np.array_equal(a.traffic_lights.state, b.traffic_lights.state)


def test_dropped_roads_are_counted_and_the_unit_is_logged(tmp_path, synth, caplog):
    data = synth.womd_dict("new")
    data["roads"].append({"geometry": [{"x": 0, "y": 0}, {"x": 1, "y": 0}], "type": "mystery", "id": 1})
    with caplog.at_level(logging.DEBUG, logger="mapdiffusion.data.womd"):
        scene = _read(tmp_path, synth, data)
    assert "1" not in scene.map.element_ids
    (dropped,) = [r.getMessage() for r in caplog.records if "dropped roads" in r.getMessage()]
    for entry in (
        "'driveway': 1",
        "'speed_bump': 1",
        "'stop_sign': 1",
        "'mystery': 1",
        "'lane (fewer than 2 points)': 1",
        "'crosswalk (fewer than 3 distinct points)': 1",
    ):
        assert entry in dropped, dropped
    info = [r for r in caplog.records if r.levelno == logging.INFO]
    assert [r.getMessage() for r in info] == [f"{STEM}.json.gz: heading unit rad"]


# ---------------------------------------------------------------- heading unit on its own


def _moving_agents(rng, num_agents=6, num_steps=30, speed=6.0):
    """Agents on straight lines at random directions; heading = direction + small noise."""
    direction = rng.uniform(-math.pi, math.pi, num_agents)
    vel = speed * np.stack([np.cos(direction), np.sin(direction)], -1)
    t = np.arange(num_steps) * 0.1
    position = rng.uniform(-50, 50, (num_agents, 1, 2)) + t[None, :, None] * vel[:, None]
    heading = direction[:, None] + np.radians(rng.normal(0, 2.0, (num_agents, num_steps)))
    valid = np.ones((num_agents, num_steps), bool)
    return heading, valid, np.broadcast_to(vel[:, None], position.shape).copy(), position


def test_heading_unit_tells_radians_from_unwrapped_degrees():
    rng = np.random.default_rng(0)
    heading, valid, velocity, position = _moving_agents(rng)
    assert heading_unit(heading, valid, velocity) == "rad"
    degrees = np.degrees(heading) + 360.0 * rng.integers(-1, 2, (len(heading), 1))
    assert heading_unit(degrees, valid, velocity) == "deg"
    # from position differences when there is no velocity
    assert heading_unit(heading, valid, position=position) == "rad"
    assert heading_unit(degrees, valid, position=position) == "deg"
    # invalid steps are never read: there the headings are radians, on two steps of three
    valid[:, np.arange(heading.shape[1]) % 3 != 0] = False
    assert heading_unit(np.where(valid, degrees, heading), valid, velocity) == "deg"


def test_heading_unit_refuses_too_little_motion_or_no_fit():
    rng = np.random.default_rng(1)
    heading, valid, velocity, _ = _moving_agents(rng)
    with pytest.raises(ValueError, match="heading: cannot tell"):
        heading_unit(heading, valid, velocity * 0.1)  # everyone slower than 2 m/s
    east = np.zeros_like(velocity)
    east[..., 0] = 8.0
    with pytest.raises(ValueError, match=r"heading: cannot tell.* 0 samples"):
        heading_unit(np.full(heading.shape, 0.05), valid, east)  # heading 0.05 reads alike both ways
    with pytest.raises(ValueError, match="heading: cannot tell radians from degrees: median"):
        heading_unit(rng.uniform(-400, 400, heading.shape), valid, velocity)  # fits neither
    toward = np.zeros_like(velocity)
    toward[..., 0], toward[..., 1] = 8.0 * math.cos(0.1), 8.0 * math.sin(0.1)
    with pytest.raises(ValueError, match=r"5\.\d deg read as rad, 5\.\d deg read as deg"):
        heading_unit(np.full(heading.shape, 0.2), valid, toward)  # 11.5 deg or 0.2 deg: both 5.6 deg off
    with pytest.raises(ValueError, match="same shape"):
        heading_unit(heading[:, :3], valid, velocity)


def test_pedestrian_headings_do_not_decide_the_unit(tmp_path, synth):
    data = synth.womd_dict("new")
    walker = data["objects"][3]
    for k in range(12):  # pedestrians side-stepping: body heading 90 deg off their motion
        extra = json.loads(json.dumps(walker))
        extra["id"] = 2000 + k
        extra["valid"] = [True] * 91
        extra["position"] = [{"x": 52.0 + k, "y": -1.0 + 0.25 * t} for t in range(91)]
        extra["velocity"] = [{"x": 0.0, "y": 2.5}] * 91
        extra["heading"] = [0.0 if k % 2 else math.pi] * 91
        data["objects"].append(extra)
    assert _read(tmp_path, synth, data).attributes["heading_unit"] == "rad"


def test_undecidable_file_raises_naming_file_and_heading(tmp_path, synth):
    data = synth.womd_dict("old")
    data["objects"] = [data["objects"][0], data["objects"][-1]]  # heading 0 and a parked thing
    path = synth.write_womd(tmp_path / f"{STEM}.json.gz", data)
    with pytest.raises(WomdFormatError, match=rf"{STEM}\.json\.gz: field 'heading': cannot tell"):
        read_womd(path)


# ---------------------------------------------------------------- bad input


def _set(*keys, value):
    def edit(d):
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value

    return edit


def _delete(*keys):
    def edit(d):
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]

    return edit


def _truncate_object(d):
    obj = d["objects"][2]
    for key in ("position", "velocity", "heading", "valid"):
        obj[key] = obj[key][:90]


BAD = {
    "missing objects": (_delete("objects"), "objects", "missing"),
    "missing roads": (_delete("roads"), "roads", "missing"),
    "missing valid": (_delete("objects", 1, "valid"), r"objects\[1\]\.valid", "missing"),
    "missing velocity": (_delete("objects", 0, "velocity"), r"objects\[0\]\.velocity", "missing"),
    "missing geometry": (_delete("roads", 0, "geometry"), r"roads\[0\]\.geometry", "missing"),
    "missing point y": (_delete("objects", 0, "position", 4, "y"), r"objects\[0\]\.position", "lacks 'y'"),
    "missing track index": (
        _delete("metadata", "tracks_to_predict", 0, "track_index"),
        r"metadata\.tracks_to_predict\[0\]\.track_index",
        "missing",
    ),
    "ragged position": (lambda d: d["objects"][1]["position"].pop(), r"objects\[1\]\.position", "ragged"),
    "ragged heading": (lambda d: d["objects"][3]["heading"].append(0.0), r"objects\[3\]\.heading", "ragged"),
    "objects of different T": (_truncate_object, r"objects\[2\]\.valid", "objects\\[0\\] has 91"),
    "ragged light": (lambda d: d["tl_states"]["100"]["x"].pop(), r"tl_states\[100\]\.x", "ragged"),
    "NaN position": (
        _set("objects", 0, "position", 3, "x", value=math.nan),
        r"objects\[0\]\.position",
        "NaN",
    ),
    "inf velocity": (
        _set("objects", 0, "velocity", 3, "y", value=math.inf),
        r"objects\[0\]\.velocity",
        "NaN",
    ),
    "NaN heading": (_set("objects", 0, "heading", 7, value=math.nan), r"objects\[0\]\.heading", "NaN"),
    "inf geometry": (_set("roads", 2, "geometry", 1, "y", value=-math.inf), r"roads\[2\]\.geometry", "NaN"),
    "NaN stop point": (_set("tl_states", "200", "y", 0, value=math.nan), r"tl_states\[200\]\.y", "NaN"),
    "objects not a list": (_set("objects", value={"0": {}}), "objects", "expected a list, got dict"),
    "object not a dict": (_set("objects", 2, value=[1, 2]), r"objects\[2\]", "expected a JSON object"),
    "string heading": (_set("objects", 0, "heading", 0, value="0.0"), r"objects\[0\]\.heading", "str"),
    "string valid": (_set("objects", 0, "valid", 0, value="true"), r"objects\[0\]\.valid", "booleans"),
    "point as a list": (_set("roads", 0, "geometry", 0, value=[0, 1]), r"roads\[0\]\.geometry", "list"),
    "bool coordinate": (
        _set("objects", 1, "position", 9, "x", value=True),
        r"objects\[1\]\.position\.x",
        "bool",
    ),
    "string size": (_set("objects", 0, "length", value="4.5"), r"objects\[0\]\.length", "str"),
    "unknown state": (
        _set("tl_states", "100", "state", 5, value="purple"),
        r"tl_states\[100\]\.state",
        "purple",
    ),
    "bad time index": (
        _set("tl_states", "200", "time_index", 3, value=91),
        r"tl_states\[200\]\.time_index",
        "",
    ),
    "ego out of range": (_set("metadata", "sdc_track_index", value=6), r"metadata\.sdc_track_index", "range"),
    "ego not an int": (
        _set("metadata", "sdc_track_index", value="0"),
        r"metadata\.sdc_track_index",
        "integer",
    ),
    "repeated prediction": (
        _set("metadata", "tracks_to_predict", value=[{"track_index": 1}, {"track_index": 1}]),
        r"metadata\.tracks_to_predict",
        "repeats",
    ),
    "duplicate ids": (_set("objects", 1, "id", value=1000), "objects", "unique"),
    "metadata not a dict": (_set("metadata", value=[0]), "metadata", "JSON object"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_names_the_file_and_the_field(tmp_path, synth, case):
    edit, field, problem = BAD[case]
    data = synth.womd_dict("new")
    edit(data)
    path = synth.write_womd(tmp_path / f"{STEM}.json.gz", data)
    with pytest.raises(WomdFormatError, match=rf"{STEM}\.json\.gz: field '{field}'.*{problem}") as info:
        read_womd(path)
    assert isinstance(info.value, ValueError) and info.value.path == path


def test_nan_at_invalid_steps_is_filler_not_an_error(tmp_path, synth):
    data = synth.womd_dict("new")
    data["objects"][1]["position"][0] = {"x": math.nan, "y": math.nan}  # step 0 of "oncoming" is invalid
    assert np.isfinite(_read(tmp_path, synth, data).tracks.position).all()


@pytest.mark.parametrize(
    ("name", "content", "problem"),
    [
        ("truncated.json.gz", "truncate", "not a readable gzip file"),
        ("garbage.json.gz", b"\x1f\x8b\x08\x00garbage-not-deflate" * 4, "not a readable gzip file"),
        ("plain.json.gz", b'{"objects": []}', "not a readable gzip file"),
        ("broken.json", b'{"objects": [', "not valid JSON"),
        ("binary.json", b"\xff\xfe\x00{", "not valid JSON"),
        ("list.json", b"[1, 2]", "expected a JSON object"),
        ("empty.json", b'{"objects": [], "roads": []}', "is empty"),
    ],
)
def test_corrupt_files_name_the_file(tmp_path, synth, name, content, problem):
    path = tmp_path / name
    if content == "truncate":
        good = gzip.compress(json.dumps(synth.womd_dict()).encode())
        content = good[: len(good) // 2]
    path.write_bytes(content)
    with pytest.raises(WomdFormatError, match=rf"{name}: field .*{problem}"):
        read_womd(path)


def test_a_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_womd(tmp_path / "nope.json.gz")


def test_an_empty_tl_states_lane_is_skipped_and_a_missing_one_is_none(tmp_path, synth):
    data = synth.womd_dict("new")
    data["tl_states"]["300"] = {"state": [], "x": [], "y": [], "z": [], "time_index": []}
    assert _read(tmp_path, synth, data).traffic_lights.lane_ids == ("100", "200")
    del data["tl_states"]
    assert _read(tmp_path, synth, data).traffic_lights is None


# ---------------------------------------------------------------- real data


DEGREE_FILES = {
    "tfrecord-00000-of-00150_238786b3cccc4a0e",
    "tfrecord-00001-of-01000_307",
    "tfrecord-00003-of-01000_109",
    "tfrecord-00004-of-00150_246",
    "tfrecord-00004-of-01000_61",
    "tfrecord-00012-of-01000_389",
}
"""The files whose headings are in degrees, as measured (the data README says 8; the data shows 6)."""


@pytest.fixture(scope="module")
def real_womd(shared_data):
    paths = sorted((shared_data / "womd").glob("*.json.gz"))
    if not paths:
        pytest.skip("no WOMD scenes under the data folder")
    return {p: read_womd(p) for p in paths}


@pytest.mark.realdata
@pytest.mark.slow
def test_real_womd_units_counts_and_masks(real_womd):
    assert len(real_womd) == 219
    units = {scene_name(p).removeprefix("womd:"): s.attributes["heading_unit"] for p, s in real_womd.items()}
    assert Counter(units.values()) == {"rad": 213, "deg": 6}
    assert {stem for stem, unit in units.items() if unit == "deg"} == DEGREE_FILES
    types = Counter(t for s in real_womd.values() for t in s.tracks.type.tolist())
    assert types == {AgentType.VEHICLE: 11_003, AgentType.PEDESTRIAN: 1_648, AgentType.CYCLIST: 74}
    assert sum(s.tracks.ego is not None for s in real_womd.values()) == 212  # files with metadata
    for scene in real_womd.values():
        tracks = scene.tracks
        assert tracks.num_steps == 91
        for values in (tracks.position, tracks.velocity, tracks.heading):
            assert (values[~tracks.valid] == 0).all() and not (values == -10000).any()
        assert (np.abs(tracks.heading) <= math.pi).all()
        if tracks.ego is not None:
            assert tracks.valid[tracks.ego].all() and tracks.type[tracks.ego] == AgentType.VEHICLE
    lights = [s.traffic_lights for s in real_womd.values() if len(s.traffic_lights)]
    assert sum(map(len, lights)) == 28 and len(lights) == 2


@pytest.mark.realdata
@pytest.mark.slow
def test_frame_real_womd_moving_vehicles_follow_centerlines_and_headings(real_womd):
    rng = np.random.default_rng(0)
    distances, heading_errors = [], []
    for scene in real_womd.values():
        tracks = scene.tracks
        moving = tracks.valid & (tracks.speed > 2.0) & (tracks.type == AgentType.VEHICLE)[:, None]
        a, t = np.nonzero(moving)
        if not len(a):
            continue
        pick = rng.choice(len(a), min(len(a), 40), replace=False)
        points = tracks.position[a[pick], t[pick]]
        lanes = scene.map.of_class(ElementClass.CENTERLINE)
        distances.append(distance_to_polylines(points, lanes, max_distance=20.0))
        velocity = tracks.velocity[a[pick], t[pick]]
        motion = np.arctan2(velocity[:, 1], velocity[:, 0])
        heading_errors.append(np.median(_angle_error(tracks.heading[a[pick], t[pick]], motion)))
    distances = np.concatenate(distances)
    # the bar for a right frame is a median under 1.5 m; WOMD's lanes are so dense that a map
    # shifted by 10 m still reads 1.54 m and by 1 m 0.69 m, so this holds to the measured 0.34 m
    # with room: 0.6 m
    assert np.median(distances) < 0.6, np.median(distances)
    # headings in radians after the unit is found: every scene agrees with the motion
    assert np.degrees(max(heading_errors)) < 10.0, np.degrees(max(heading_errors))
