"""Argoverse 2 readers: synthetic maps, forecasting scenarios, sensor logs; real frame test."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.data import av2
from mapdiffusion.data.schema import VEHICLE_TYPES, ElementClass
from mapdiffusion.geometry import distance_to_polylines, points_in_polygon, polyline_length

pytest.importorskip("pyarrow")


# ---------------------------------------------------------------- map


@pytest.fixture
def synthetic_map(tmp_path, synth):
    return av2.read_av2_map(synth.write_av2_map(tmp_path / "log_map_archive_x____PIT_city_1.json"))


def test_map_frame_and_city_from_file_name(synthetic_map, tmp_path, synth):
    assert synthetic_map.frame == "av2:city:PIT"
    other = av2.read_av2_map(synth.write_av2_map(tmp_path / "log_map_archive_y.json"))
    assert other.frame == "av2:city:unknown"
    assert av2.read_av2_map(tmp_path / "log_map_archive_y.json", city="ATX").frame == "av2:city:ATX"


def test_dividers_are_marked_deduplicated_joined_and_not_on_boundaries(tmp_path, synth):
    path = synth.write_av2_map(tmp_path / "log_map_archive_x.json")
    kept = av2.read_av2_map(path, remove_boundary_dividers=False).of_class(ElementClass.DIVIDER)
    # y = 0 (solid) and y = 3.5 (dashed, shared by A and B): each once, joined across segments;
    # y = 7 has mark type NONE and is no divider
    assert sorted(round(float(d[:, 1].mean()), 3) for d in kept) == [0.0, 3.5]
    assert [round(polyline_length(d), 6) for d in kept] == [200.0, 200.0]
    pruned = av2.read_av2_map(path).of_class(ElementClass.DIVIDER)
    assert len(pruned) == 1 and np.allclose(pruned[0][:, 1], 3.5)  # y = 0 runs along the edge


def test_boundary_is_the_outline_of_the_union_of_drivable_areas(synthetic_map):
    (boundary,) = synthetic_map.of_class(ElementClass.BOUNDARY)
    assert np.allclose(boundary[0], boundary[-1])  # closed
    assert polyline_length(boundary) == pytest.approx(2 * (200 + 7))
    # the shared edge x = 100 is interior: no boundary point strictly inside the road at x = 100
    at_100 = boundary[np.isclose(boundary[:, 0], 100.0)]
    assert ((at_100[:, 1] <= 1e-9) | (at_100[:, 1] >= 7 - 1e-9)).all()
    assert len(synthetic_map.drivable_areas) == 2


def test_drivable_area_boundaries_keeps_disjoint_polygons_closed():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    lines = av2.drivable_area_boundaries([square, square + 5])
    assert len(lines) == 2
    assert all(np.allclose(line[0], line[-1]) and len(line) == 5 for line in lines)


def test_crossing_is_closed_polygon_edge1_then_reversed_edge2(synthetic_map):
    (ring,) = synthetic_map.of_class(ElementClass.PED_CROSSING)
    assert np.allclose(ring, [[50, 0], [50, 7], [54, 7], [54, 0], [50, 0]])


def test_centerlines_average_resampled_boundaries(synthetic_map):
    centers = synthetic_map.of_class(ElementClass.CENTERLINE)
    assert len(centers) == 4
    assert all(c.shape == (av2.NUM_CENTERLINE_POINTS, 2) for c in centers)
    ys = sorted(round(float(c[:, 1].mean()), 6) for c in centers)
    assert ys == [1.75, 1.75, 5.25, 5.25]
    assert np.allclose(np.diff(centers[0][:, 0]), 100 / 9)  # equal arc-length spacing


def test_av2_centerline_matches_hand_computation():
    left = np.array([[0.0, 2.0], [10.0, 2.0]])
    right = np.array([[0.0, 0.0], [4.0, 0.0], [10.0, 0.0]])
    center = av2.av2_centerline(left, right, 3)
    assert np.allclose(center, [[0, 1], [5, 1], [10, 1]])


def test_map_without_lane_segments_is_refused(tmp_path):
    path = tmp_path / "log_map_archive_bad.json"
    path.write_text('{"drivable_areas": {}}')
    with pytest.raises(ValueError, match="lane_segments"):
        av2.read_av2_map(path)


# ---------------------------------------------------------------- real data


def _moving_vehicle_points(scene):
    tracks = scene.tracks
    vehicles = np.isin(tracks.type, [int(t) for t in VEHICLE_TYPES])[:, None]
    return tracks.position[vehicles & tracks.valid & (tracks.speed > 1.0)]


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["av2-sensor:7fab2350", "av2-sensor:adcf7d18"])
def test_frame_moving_vehicles_follow_lanes_and_stay_on_the_road(real_scenes, name):
    scene = real_scenes[name]
    points = _moving_vehicle_points(scene)
    assert len(points) > 500
    dist = distance_to_polylines(points, scene.map.of_class(ElementClass.CENTERLINE), 50.0)
    inside = np.zeros(len(points), dtype=bool)
    for area in scene.map.drivable_areas:
        inside |= points_in_polygon(points, area)
    # README: 0.6-1.0 m and 90-95 %; a frame error (ego pose not applied, wrong yaw sign,
    # swapped axes) puts vehicles metres off the lanes and off the road
    assert np.median(dist) < 1.5, np.median(dist)
    assert inside.mean() >= 0.85, inside.mean()


@pytest.mark.realdata
def test_frame_forecasting_vehicles_follow_lanes(real_scenes):
    scene = real_scenes["av2-forecasting:0a1e6f0a"]
    points = _moving_vehicle_points(scene)
    dist = distance_to_polylines(points, scene.map.of_class(ElementClass.CENTERLINE), 50.0)
    assert np.median(dist) < 1.5


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["av2-sensor:7fab2350", "av2-sensor:adcf7d18", "av2-forecasting:0a1e6f0a"])
def test_real_headings_agree_with_velocities(real_scenes, name):
    tracks = real_scenes[name].tracks
    fast = tracks.valid & (tracks.speed > 2.0)
    fast &= np.isin(tracks.type, [int(t) for t in VEHICLE_TYPES])[:, None]
    motion = np.arctan2(tracks.velocity[..., 1], tracks.velocity[..., 0])
    gap = np.abs(np.angle(np.exp(1j * (motion - tracks.heading))))[fast]
    assert np.median(gap) < 0.1


@pytest.mark.realdata
def test_real_maps_match_readme_sizes(real_scenes):
    counts = {
        name: real_scenes[name].map.class_counts()[ElementClass.CENTERLINE]
        for name in ("av2-sensor:7fab2350", "av2-sensor:adcf7d18", "av2-forecasting:0a1e6f0a")
    }
    assert counts == {
        "av2-sensor:7fab2350": 183,
        "av2-sensor:adcf7d18": 199,
        "av2-forecasting:0a1e6f0a": 71,
    }
    crossings = [real_scenes[n].map.class_counts()[ElementClass.PED_CROSSING] for n in counts]
    assert crossings == [11, 11, 6]
    assert real_scenes["av2-sensor:7fab2350"].tracks.num_agents == 114 + 1  # + the ego


@pytest.mark.realdata
def test_derived_centerlines_match_the_stored_ones(shared_data):
    import json

    (path,) = (shared_data / "av2" / "forecasting").rglob("log_map_archive_*.json")
    data = json.loads(path.read_text())
    av2_map = av2.read_av2_map(path)
    derived = dict(zip(av2_map.element_ids, av2_map.elements, strict=True))
    for seg_id, seg in data["lane_segments"].items():
        stored = np.array([[p["x"], p["y"]] for p in seg["centerline"]])
        ours = derived[f"lane:{seg_id}:centerline"]
        assert distance_to_polylines(stored, [ours]).max() < 0.2  # 10 points cut curves a little
        left = np.array([[p["x"], p["y"]] for p in seg["left_lane_boundary"]])
        right = np.array([[p["x"], p["y"]] for p in seg["right_lane_boundary"]])
        same_count = av2.av2_centerline(left, right, len(stored))
        assert np.abs(same_count - stored).max() < 0.02


@pytest.mark.realdata
def test_map_reader_matches_the_av2_api(shared_data):
    map_api = pytest.importorskip("av2.map.map_api", reason="the av2 package is not installed")
    for path in sorted((shared_data / "av2").rglob("log_map_archive_*.json")):
        reference = map_api.ArgoverseStaticMap.from_json(path)
        ours = av2.read_av2_map(path)
        by_id = dict(zip(ours.element_ids, ours.elements, strict=True))
        for seg_id in reference.vector_lane_segments:
            expected = reference.get_lane_segment_centerline(seg_id)[:, :2]
            assert np.allclose(by_id[f"lane:{seg_id}:centerline"], expected, atol=1e-6)
        for pc_id, pc in reference.vector_pedestrian_crossings.items():
            ring = by_id[f"crossing:{pc_id}"]
            assert np.allclose(ring[:2], pc.edge1.xyz[:, :2])
            assert np.allclose(ring[2:4], pc.edge2.xyz[::-1, :2])
        assert len(ours.drivable_areas) == len(reference.vector_drivable_areas)
