"""CommonRoad XML reader on synthetic 2018b/2020a files and the real NGSIM scenarios."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.data.commonroad import read_commonroad
from mapdiffusion.data.schema import AgentType, ElementClass
from mapdiffusion.geometry import distance_to_polylines, points_in_polygon


@pytest.mark.parametrize("version", ["2018b", "2020a"])
def test_lanelets_and_dynamic_obstacles(tmp_path, synth, version):
    scene = read_commonroad(synth.write_commonroad(tmp_path / "SYN-1_1_T-1.xml", version))
    assert scene.name == "commonroad:SYN-1_1_T-1"
    assert scene.map.frame == scene.tracks.frame == "commonroad:SYN-1_1_T-1"
    dividers = scene.map.of_class(ElementClass.DIVIDER)
    boundaries = scene.map.of_class(ElementClass.BOUNDARY)
    # the shared bound y = 3.5 is sampled differently by the two lanelets but kept once
    assert len(dividers) == 1 and np.allclose(dividers[0][:, 1], 3.5)
    assert sorted(float(b[0, 1]) for b in boundaries) == [0.0, 7.0]
    centers = scene.map.of_class(ElementClass.CENTERLINE)
    assert sorted(round(float(c[:, 1].mean()), 6) for c in centers) == [1.75, 5.25]
    assert len(scene.map.drivable_areas) == 2
    tracks = scene.tracks
    assert tracks.track_ids == ("7",)  # the static obstacle is not a track
    assert tracks.ego is None and tracks.type[0] == AgentType.VEHICLE
    assert tracks.num_steps == 6 and np.allclose(tracks.timestamps, np.arange(6) * 0.1)
    assert np.allclose(tracks.position[0, :, 0], 10 + np.arange(6))
    assert np.allclose(tracks.velocity[0], [10.0, 0.0])
    assert np.allclose(tracks.size[0], [4.5, 1.8])


def test_not_commonroad_is_refused(tmp_path):
    path = tmp_path / "x.xml"
    path.write_text("<osm></osm>")
    with pytest.raises(ValueError, match="not a CommonRoad scenario"):
        read_commonroad(path)


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["commonroad:USA_US101-3_3_T-1", "commonroad:USA_US101-4_1_T-1"])
def test_real_ngsim_vehicles_drive_in_the_lanelets(real_scenes, name):
    scene = real_scenes[name]
    tracks = scene.tracks
    points = tracks.position[tracks.valid & (tracks.speed > 1.0)]
    assert len(points) > 100
    dist = distance_to_polylines(points, scene.map.of_class(ElementClass.CENTERLINE), 50.0)
    inside = np.zeros(len(points), dtype=bool)
    for area in scene.map.drivable_areas:
        inside |= points_in_polygon(points, area)
    assert np.median(dist) < 1.0 and inside.mean() > 0.95
    counts = scene.map.class_counts()
    assert counts[ElementClass.CENTERLINE] == 12 and counts[ElementClass.DIVIDER] > 0
