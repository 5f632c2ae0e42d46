"""Small synthetic data files in every supported format, and the real scenes loaded once.

The synthetic world is a straight two-lane road along +x in a "city" frame:

* lanes A (right, y in [0, 3.5]) and B (left, y in [3.5, 7]), each as two segments x in
  [0, 100] and [100, 200]; A's right boundary (y = 0) is SOLID_WHITE, the shared boundary
  (y = 3.5) DASHED_WHITE, B's left boundary (y = 7) has mark type NONE;
* two drivable areas [0, 100] x [0, 7] and [100, 200] x [0, 7] sharing the edge x = 100;
* one crossing between x = 50 and x = 54.

The Waymo Open Motion JSON writer (:func:`womd_dict`) puts the same road, with more agents, in
either generation of the GPUDrive / Nocturne layout: ``"new"`` (``scenario_id``, ``metadata``,
object ids, headings in radians, traffic lights) or ``"old"`` (none of those, headings in
unwrapped degrees).
"""

from __future__ import annotations

import copy
import gzip
import json
import math
import pickle
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import pytest

LANE_WIDTH = 3.5


def _pts(xy, z=0.0):
    return [{"x": float(x), "y": float(y), "z": float(z)} for x, y in xy]


def write_av2_map(path: Path) -> Path:
    """Write the synthetic road as a ``log_map_archive_*.json``."""
    segments = {}
    for lane, (y_right, y_left, right_mark, left_mark) in {
        "A": (0.0, LANE_WIDTH, "SOLID_WHITE", "DASHED_WHITE"),
        "B": (LANE_WIDTH, 2 * LANE_WIDTH, "DASHED_WHITE", "NONE"),
    }.items():
        for part, (x0, x1) in enumerate([(0.0, 100.0), (100.0, 200.0)]):
            seg_id = {"A": 10, "B": 20}[lane] + part
            xs = np.linspace(x0, x1, 6)
            segments[str(seg_id)] = {
                "id": seg_id,
                "is_intersection": False,
                "lane_type": "VEHICLE",
                # the left boundary has more points than the right: centerlines must resample
                "left_lane_boundary": _pts([(x, y_left) for x in np.linspace(x0, x1, 11)], 1.0),
                "right_lane_boundary": _pts([(x, y_right) for x in xs], 1.0),
                "left_lane_mark_type": left_mark,
                "right_lane_mark_type": right_mark,
                "successors": [seg_id + 1] if part == 0 else [],
                "predecessors": [seg_id - 1] if part == 1 else [],
                "left_neighbor_id": 20 + part if lane == "A" else None,
                "right_neighbor_id": 10 + part if lane == "B" else None,
            }
    # the shared boundary must be identical in A and B (as in av2): copy A's left to B's right
    for part in (0, 1):
        segments[str(20 + part)]["right_lane_boundary"] = segments[str(10 + part)]["left_lane_boundary"]
    areas = {
        "1": {"id": 1, "area_boundary": _pts([(0, 0), (100, 0), (100, 7), (0, 7)])},
        "2": {"id": 2, "area_boundary": _pts([(100, 0), (200, 0), (200, 7), (100, 7)])},
    }
    crossings = {
        "5": {"id": 5, "edge1": _pts([(50, 0), (50, 7)]), "edge2": _pts([(54, 0), (54, 7)])},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps({"lane_segments": segments, "drivable_areas": areas, "pedestrian_crossings": crossings})
    )
    return path


def yaw_quaternion(yaw):
    """``(..., 4)`` quaternions (w, x, y, z) of rotations about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], -1)


EGO_YAW = 0.3
EGO_START = np.array([20.0, 1.75])
EGO_SPEED = 5.0
CAR_OFFSET = np.array([12.0, 3.5])  # a car ahead and to the left, in the ego frame
NUM_STEPS = 10


def write_av2_sensor_log(folder: Path, with_ego_rows: bool = False) -> Path:
    """A sensor log: ego drives along its heading at 5 m/s; a car keeps a fixed offset in the
    ego frame; a bollard stands still in the city. Poses are at 4x the annotation rate."""
    feather = pytest.importorskip("pyarrow.feather")
    pa = pytest.importorskip("pyarrow")
    folder.mkdir(parents=True, exist_ok=True)
    write_av2_map(folder / "map" / "log_map_archive_synthetic____PIT_city_1.json")
    t0 = 315_966_253_000_000_000
    ann_ts = t0 + np.arange(NUM_STEPS) * 100_000_000
    pose_ts = t0 + np.arange(NUM_STEPS * 4) * 25_000_000
    direction = np.array([np.cos(EGO_YAW), np.sin(EGO_YAW)])
    ego_xy = EGO_START + EGO_SPEED * ((pose_ts - t0) * 1e-9)[:, None] * direction
    q = yaw_quaternion(np.full(len(pose_ts), EGO_YAW))
    feather.write_feather(
        pa.table(
            {
                "timestamp_ns": pose_ts,
                "qw": q[:, 0],
                "qx": q[:, 1],
                "qy": q[:, 2],
                "qz": q[:, 3],
                "tx_m": ego_xy[:, 0],
                "ty_m": ego_xy[:, 1],
                "tz_m": np.full(len(pose_ts), 1.0),
            }
        ),
        folder / "city_SE3_egovehicle.feather",
    )
    rows = {
        k: []
        for k in [
            "timestamp_ns",
            "track_uuid",
            "category",
            "length_m",
            "width_m",
            "height_m",
            "qw",
            "qx",
            "qy",
            "qz",
            "tx_m",
            "ty_m",
            "tz_m",
            "num_interior_pts",
        ]
    }

    def add(ts, uuid, cat, size, yaw, xy):
        qq = yaw_quaternion(yaw)
        for key, value in zip(
            rows,
            [ts, uuid, cat, *size, *qq, xy[0], xy[1], 0.0, 10],
            strict=True,
        ):
            rows[key].append(value)

    bollard_city = np.array([60.0, 7.5])
    rot = np.array([[np.cos(EGO_YAW), -np.sin(EGO_YAW)], [np.sin(EGO_YAW), np.cos(EGO_YAW)]])
    for k, ts in enumerate(ann_ts):
        ego_now = EGO_START + EGO_SPEED * (k * 0.1) * direction
        if k != 4:  # the car is missed at step 4: velocities must use valid neighbours only
            add(int(ts), "car", "REGULAR_VEHICLE", (4.5, 1.9, 1.5), 0.1, CAR_OFFSET)
        add(int(ts), "bollard", "BOLLARD", (0.3, 0.3, 1.0), 0.0, rot.T @ (bollard_city - ego_now))
        if with_ego_rows:
            add(int(ts), "ego-uuid", "EGO_VEHICLE", (4.877, 2.0, 1.473), 0.0, np.zeros(2))
    name = "annotations_with_ego.feather" if with_ego_rows else "annotations.feather"
    feather.write_feather(pa.table(rows), folder / name)
    return folder


def write_av2_forecasting(folder: Path) -> Path:
    """A forecasting scenario: AV and a car drive along lane A, a pedestrian walks."""
    pq = pytest.importorskip("pyarrow.parquet")
    pa = pytest.importorskip("pyarrow")
    folder.mkdir(parents=True, exist_ok=True)
    sid = folder.name
    write_av2_map(folder / f"log_map_archive_{sid}.json")
    num = 11
    cols = {
        k: []
        for k in [
            "observed",
            "track_id",
            "object_type",
            "object_category",
            "timestep",
            "position_x",
            "position_y",
            "heading",
            "velocity_x",
            "velocity_y",
            "scenario_id",
            "start_timestamp",
            "end_timestamp",
            "num_timestamps",
            "focal_track_id",
            "city",
            "map_id",
            "slice_id",
        ]
    }
    tracks = {
        "AV": ("vehicle", (10.0, 1.75), (8.0, 0.0), range(num)),
        "42": ("vehicle", (30.0, 5.25), (6.0, 0.0), range(2, num)),
        "7": ("pedestrian", (52.0, -1.0), (0.0, 1.2), range(0, 5)),
    }
    for tid, (kind, start, vel, steps) in tracks.items():
        for t in steps:
            values = [
                True,
                tid,
                kind,
                0,
                t,
                start[0] + vel[0] * 0.1 * t,
                start[1] + vel[1] * 0.1 * t,
                float(np.arctan2(vel[1], vel[0])),
                vel[0],
                vel[1],
                sid,
                1.0e17,
                1.0e17 + 1.0e9,
                num,
                "42",
                "austin",
                1,
                "s",
            ]
            for key, value in zip(cols, values, strict=True):
                cols[key].append(value)
    pq.write_table(pa.table(cols), folder / f"scenario_{sid}.parquet")
    return folder


def scenarionet_dict(num_steps: int = 20) -> dict:
    """A ScenarioNet-style scenario dict along the synthetic road (global frame)."""
    t = np.arange(num_steps) * 0.1
    lane = [(x, 1.75, 0.0) for x in np.linspace(0, 100, 11)]  # (x, y, heading) like nuScenes
    ego_pos = np.stack([10 + 6 * t, np.full(num_steps, 1.8), np.zeros(num_steps)], -1)

    def state(pos, vel, heading, size, valid):
        return {
            "position": pos,
            "velocity": vel,
            "heading": heading,
            "valid": valid.astype(np.float64),
            "length": np.full((num_steps, 1), size[0]),
            "width": np.full((num_steps, 1), size[1]),
            "height": np.full((num_steps, 1), size[2]),
        }

    car_valid = np.arange(num_steps) >= 5
    return {
        "id": "scene-9999",
        "version": "synthetic",
        "length": num_steps,
        "metadata": {
            "dataset": "nuscenes",
            "map": "boston-seaport",
            "sdc_id": "ego",
            "ts": t,
            "sample_rate": 0.1,
            "id": "scene-9999",
        },
        "map_features": {
            "lane-1": {
                "type": "LANE_SURFACE_STREET",
                "polyline": lane,
                "polygon": [[0, 0], [100, 0], [100, 3.5], [0, 3.5]],
            },
            "line-1": {
                "type": "ROAD_LINE_SOLID_SINGLE_WHITE",
                "polyline": np.array([[0.0, 3.5], [100.0, 3.5]]),
            },
            "line-2": {"type": "ROAD_LINE_BROKEN_SINGLE_YELLOW", "polyline": [[0, 7], [50, 7]]},
            "cw-1": {
                "type": "CROSSWALK",
                "polyline": [[50, 0], [54, 0]],
                "polygon": [[50, 0], [54, 0], [54, 7], [50, 7]],
            },
            "stop-1": {"type": "STOP_SIGN", "polyline": [[60, 0]]},
        },
        "tracks": {
            "ego": {
                "type": "VEHICLE",
                "metadata": {},
                "state": state(
                    ego_pos,
                    np.tile([6.0, 0.0], (num_steps, 1)),
                    np.zeros(num_steps),
                    (4.0, 1.8, 1.5),
                    np.ones(num_steps, bool),
                ),
            },
            "car-1": {
                "type": "VEHICLE",
                "metadata": {},
                "state": state(
                    np.where(car_valid[:, None], [[40.0, 5.0, 0.0]], 0.0),
                    np.zeros((num_steps, 2)),
                    np.full(num_steps, 0.2),
                    (4.5, 2.0, 1.6),
                    car_valid,
                ),
            },
            "cone-1": {
                "type": "TRAFFIC_CONE",
                "metadata": {},
                "state": state(
                    np.tile([70.0, 0.5, 0.0], (num_steps, 1)),
                    np.zeros((num_steps, 2)),
                    np.zeros(num_steps),
                    (0.3, 0.3, 0.7),
                    np.ones(num_steps, bool),
                ),
            },
        },
        "dynamic_map_states": {},
    }


def write_scenarionet(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(scenarionet_dict(), f, protocol=4)
    return path


COMMONROAD_XML = """<?xml version="1.0" encoding="UTF-8"?>
<commonRoad timeStepSize="0.1" commonRoadVersion="{version}" benchmarkID="SYN-1_1_T-1">
  <lanelet id="1">
    <leftBound><point><x>0</x><y>3.5</y></point><point><x>50</x><y>3.5</y></point>
      <point><x>100</x><y>3.5</y></point></leftBound>
    <rightBound><point><x>0</x><y>0</y></point><point><x>100</x><y>0</y></point></rightBound>
    <adjacentLeft ref="2" drivingDir="same"/>
  </lanelet>
  <lanelet id="2">
    <leftBound><point><x>0</x><y>7</y></point><point><x>100</x><y>7</y></point></leftBound>
    <rightBound><point><x>0</x><y>3.5</y></point><point><x>25</x><y>3.5</y></point>
      <point><x>75</x><y>3.5</y></point><point><x>100</x><y>3.5</y></point></rightBound>
    <adjacentRight ref="1" drivingDir="same"/>
  </lanelet>
  {obstacles}
</commonRoad>
"""


def _cr_state(step, x, y, theta, v):
    return (
        f"<position><point><x>{x}</x><y>{y}</y></point></position>"
        f"<orientation><exact>{theta}</exact></orientation>"
        f"<time><exact>{step}</exact></time><velocity><exact>{v}</exact></velocity>"
    )


def write_commonroad(path: Path, version: str = "2020a") -> Path:
    """Two adjacent lanelets; a car at 10 m/s heading +x (steps 0-5) and a static obstacle."""
    states = "".join(f"<state>{_cr_state(k, 10 + 1.0 * k, 1.75, 0.0, 10.0)}</state>" for k in range(1, 6))
    car_body = (
        "<type>car</type><shape><rectangle><length>4.5</length><width>1.8</width></rectangle>"
        f"</shape><initialState>{_cr_state(0, 10.0, 1.75, 0.0, 10.0)}</initialState>"
        f"<trajectory>{states}</trajectory>"
    )
    if version == "2018b":
        obstacles = (
            f'<obstacle id="7"><role>dynamic</role>{car_body}</obstacle>'
            '<obstacle id="8"><role>static</role><type>parkedVehicle</type></obstacle>'
        )
    else:
        obstacles = (
            f'<dynamicObstacle id="7">{car_body}</dynamicObstacle>'
            '<staticObstacle id="8"><type>parkedVehicle</type></staticObstacle>'
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(COMMONROAD_XML.format(version=version, obstacles=obstacles))
    return path


WOMD_STEPS = 91
WOMD_FILLER = -10000.0
WOMD_AGENTS = {
    # name: (type, start (m), velocity (m/s), heading (rad), valid steps, filler at invalid steps)
    "ego": ("vehicle", (10.0, 1.75), (10.0, 0.0), 0.0, range(0, 91), WOMD_FILLER),
    "oncoming": ("vehicle", (190.0, 5.25), (-8.0, 0.0), math.pi, range(5, 91), WOMD_FILLER),
    "crossing": ("vehicle", (60.0, -40.0), (0.0, 6.0), math.pi / 2, range(0, 60), 0.0),
    "walker": ("pedestrian", (52.0, -1.0), (0.0, 1.4), math.pi / 2, range(10, 50), 0.0),
    "cyclist": ("cyclist", (30.0, 0.5), (4.8, -3.0), math.atan2(-3.0, 4.8), range(0, 91), WOMD_FILLER),
    "thing": ("unset", (80.0, 8.0), (0.0, 0.0), 1.0, range(0, 91), WOMD_FILLER),
}
"""The synthetic WOMD agents, in object order; every one moves in a straight line."""
WOMD_DEG_OFFSETS = {"oncoming": 360.0, "crossing": -360.0, "cyclist": 360.0}
"""Turns (deg) the old writer adds to an agent's heading: its degrees are not wrapped."""
WOMD_LIGHTS = {
    # lane id: (state per listed step, listed steps, stop point)
    "100": (["stop"] * 20 + ["go"] * 30 + ["caution"] * 10, list(range(60)), (95.0, 1.75)),
    "200": (["arrow_stop", "arrow_caution", "arrow_go", "unknown", "go"], [0, 1, 2, 45, 90], (98.0, 5.25)),
}


def _womd_points(xy, z: float | None = 0.0) -> list[dict]:
    if z is None:
        return [{"x": float(x), "y": float(y)} for x, y in xy]
    return [{"x": float(x), "y": float(y), "z": float(z)} for x, y in xy]


def womd_agent_arrays(name: str) -> dict[str, np.ndarray]:
    """The true ``(T, 2)`` position and velocity, ``(T,)`` heading (rad) and valid of an agent."""
    _, start, vel, heading, steps, _ = WOMD_AGENTS[name]
    t = np.arange(WOMD_STEPS) * 0.1
    valid = np.isin(np.arange(WOMD_STEPS), list(steps))
    position = np.asarray(start) + t[:, None] * np.asarray(vel)
    return {
        "position": np.where(valid[:, None], position, 0.0),
        "velocity": np.where(valid[:, None], np.broadcast_to(vel, (WOMD_STEPS, 2)), 0.0),
        "heading": np.where(valid, heading, 0.0),
        "valid": valid,
    }


def womd_dict(generation: str = "new") -> dict:
    """A WOMD scene in GPUDrive / Nocturne JSON on the synthetic road.

    Args:
        generation: ``"new"`` (``scenario_id``, ``metadata`` with the ego and two tracks to
            predict, object ids, heights, radians, two traffic lights) or ``"old"`` (no
            ``scenario_id``, ``metadata``, ids, heights or ``z``, unwrapped degrees, no lights).
    """
    assert generation in ("new", "old")
    new = generation == "new"
    objects = []
    for k, name in enumerate(WOMD_AGENTS):
        kind, _, _, heading, _, filler = WOMD_AGENTS[name]
        true = womd_agent_arrays(name)
        valid = true["valid"]
        position = np.where(valid[:, None], true["position"], filler)
        velocity = np.where(valid[:, None], true["velocity"], filler)
        value = heading if new else math.degrees(heading) + WOMD_DEG_OFFSETS.get(name, 0.0)
        obj = {
            "position": _womd_points(position, 1.5 if new else None),
            "width": 2.0,
            "length": 4.5 + k,
            "heading": np.where(valid, value, filler).tolist(),
            "velocity": _womd_points(velocity, None),
            "valid": valid.tolist(),
            "goalPosition": {"x": float(position[-1, 0]), "y": float(position[-1, 1]), "z": 0.0},
            "type": kind,
        }
        if new:
            obj.update(height=1.5, id=1000 + k, mark_as_expert=False)
        objects.append(obj)
    xs = np.linspace(0.0, 200.0, 41)
    roads = [
        {"geometry": _womd_points([(x, 1.75) for x in xs]), "type": "lane", "id": 100},
        {"geometry": _womd_points([(x, 5.25) for x in xs[::-1]]), "type": "lane", "id": 200},
        {"geometry": _womd_points([(0, 3.5), (200, 3.5)]), "type": "road_line", "id": 300},
        {"geometry": _womd_points([(0, 0), (200, 0)]), "type": "road_edge", "id": 400},
        {"geometry": _womd_points([(0, 7), (200, 7)]), "type": "road_edge", "id": 401},
        {"geometry": _womd_points([(50, 0), (54, 0), (54, 7), (50, 7)]), "type": "crosswalk", "id": 500},
        {
            "geometry": _womd_points([(120, 0), (124, 0), (124, 7), (120, 7), (120, 0)]),
            "type": "crosswalk",
            "id": 501,
        },
        {"geometry": _womd_points([(70, 0), (72, -5), (68, -5)]), "type": "driveway", "id": 600},
        {"geometry": _womd_points([(90, 0), (90, 3.5)]), "type": "speed_bump", "id": 700},
        {"geometry": _womd_points([(95, 0)]), "type": "stop_sign", "id": 800},
        {"geometry": _womd_points([(10, 10)]), "type": "lane", "id": 900},  # one point: dropped
        {"geometry": _womd_points([(0, 9), (1, 9), (0, 9)]), "type": "crosswalk", "id": 901},  # 2 distinct
    ]
    if not new:
        for road in roads:
            del road["id"]
    data = {"name": "synthetic.json", "objects": objects, "roads": roads, "tl_states": {}}
    if new:
        data["scenario_id"] = "feedc0ffee123456"
        data["metadata"] = {
            "sdc_track_index": 0,
            "tracks_to_predict": [{"track_index": 1, "difficulty": 1}, {"track_index": 4, "difficulty": 2}],
            "objects_of_interest": [],
        }
        data["tl_states"] = {
            lane: {
                "state": states,
                "x": [stop[0] + 0.01 * (i % 3 - 1) for i in range(len(steps))],
                "y": [stop[1]] * len(steps),
                "z": [0.0] * len(steps),
                "time_index": steps,
            }
            for lane, (states, steps, stop) in WOMD_LIGHTS.items()
        }
    return copy.deepcopy(data)


def write_womd(path: Path, data: dict | None = None) -> Path:
    """Write a WOMD scene dict (:func:`womd_dict` by default) as ``.json.gz`` or ``.json`` by suffix."""
    data = womd_dict() if data is None else data
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = json.dumps(data).encode()
    path.write_bytes(gzip.compress(raw) if path.name.endswith(".gz") else raw)
    return path


@pytest.fixture
def synthetic_root(tmp_path: Path) -> Path:
    """A data root with the layout of shared/data holding one synthetic scene of each kind."""
    root = tmp_path / "data"
    write_av2_sensor_log(root / "av2" / "sensor" / "11111111-aaaa-bbbb-cccc-000000000001")
    write_av2_forecasting(root / "av2" / "forecasting" / "22222222-aaaa-bbbb-cccc-000000000002")
    write_scenarionet(root / "nuscenes_mini" / "sd_nuscenes_v1.0-mini_scene-9999.pkl")
    write_commonroad(root / "commonroad_ngsim" / "SYN-1_1_T-1.xml")
    write_womd(root / "womd" / "tfrecord-00000-of-00001_feedc0ffee123456.json.gz")
    return root


class LazyScenes(Mapping):
    """Scenes by name, each loaded on first access and kept (the WOMD folder alone holds 219)."""

    def __init__(self, refs) -> None:
        self._refs = {ref.name: ref for ref in refs}
        self._loaded: dict = {}

    def __getitem__(self, name: str):
        if name not in self._loaded:
            self._loaded[name] = self._refs[name].load()
        return self._loaded[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._refs)

    def __len__(self) -> int:
        return len(self._refs)


@pytest.fixture(scope="session")
def real_scenes(shared_data: Path) -> Mapping:
    """Every scene of the real data folder by name, each loaded once per session when first used."""
    pytest.importorskip("pyarrow")
    from mapdiffusion.data import discover_scenes

    return LazyScenes(discover_scenes(shared_data))


@pytest.fixture(scope="session")
def synth():
    """The builders and constants of this file, for tests (conftest is not importable)."""
    import types

    return types.SimpleNamespace(
        write_av2_map=write_av2_map,
        write_av2_sensor_log=write_av2_sensor_log,
        write_av2_forecasting=write_av2_forecasting,
        scenarionet_dict=scenarionet_dict,
        write_scenarionet=write_scenarionet,
        write_commonroad=write_commonroad,
        womd_dict=womd_dict,
        womd_agent_arrays=womd_agent_arrays,
        write_womd=write_womd,
        WOMD_AGENTS=WOMD_AGENTS,
        WOMD_LIGHTS=WOMD_LIGHTS,
        WOMD_STEPS=WOMD_STEPS,
        WOMD_FILLER=WOMD_FILLER,
        yaw_quaternion=yaw_quaternion,
        EGO_YAW=EGO_YAW,
        EGO_START=EGO_START,
        EGO_SPEED=EGO_SPEED,
        CAR_OFFSET=CAR_OFFSET,
        NUM_STEPS=NUM_STEPS,
        LANE_WIDTH=LANE_WIDTH,
    )
