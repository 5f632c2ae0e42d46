"""Pose sampling along moving tracks."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.data.sampling import PoseSampler, sample_patches
from mapdiffusion.data.schema import AgentType, ElementClass, MapData, Scene, Tracks


def _scene(num_steps=40):
    t = np.arange(num_steps) * 0.1
    a = 4
    position = np.zeros((a, num_steps, 2))
    position[0, :, 0] = 5.0 * t  # ego, 5 m/s
    position[1, :, 0] = 10 + 0.5 * t  # slow car, 0.5 m/s
    position[2, :, 0] = 20 + 8.0 * t  # fast car
    position[3, :, 0] = 1.5 * t  # pedestrian, 1.5 m/s
    velocity = np.gradient(position, t, axis=1)
    valid = np.ones((a, num_steps), dtype=bool)
    valid[2, :10] = False
    tracks = Tracks(
        timestamps=t,
        position=position,
        heading=np.zeros((a, num_steps)),
        velocity=velocity,
        valid=valid,
        type=[AgentType.VEHICLE, AgentType.VEHICLE, AgentType.BUS, AgentType.PEDESTRIAN],
        size=np.ones((a, 2)),
        track_ids=["ego", "slow", "fast", "walker"],
        frame="f",
        ego=0,
    )
    road = MapData([np.array([[-50.0, 1.0], [200.0, 1.0]])], [ElementClass.DIVIDER], "f", "x")
    return Scene(road, tracks, "toy")


def test_poses_come_from_moving_vehicles_and_the_ego():
    poses = PoseSampler(stride=1).poses(_scene().tracks)
    tracks = {p.track_index for p in poses}
    assert tracks == {0, 2}  # not the slow car, not the pedestrian
    assert all(p.time_index >= 10 for p in poses if p.track_index == 2)
    assert len(poses) == 40 + 30
    assert {p.track_index for p in PoseSampler(stride=1, include_ego=False).poses(_scene().tracks)} == {2}
    walkers = PoseSampler(stride=1, agent_types=[AgentType.PEDESTRIAN], include_ego=False)
    assert {p.track_index for p in walkers.poses(_scene().tracks)} == {3}


def test_stride_seed_and_max_poses():
    tracks = _scene().tracks
    strided = PoseSampler(stride=10, seed=3).poses(tracks)
    steps = [p.time_index for p in strided if p.track_index == 0]
    assert len(steps) == 4 and set(np.diff(steps)) == {10}
    again = PoseSampler(stride=10, seed=3).poses(tracks)
    assert [(p.track_index, p.time_index) for p in again] == [(p.track_index, p.time_index) for p in strided]
    offsets = {PoseSampler(stride=10, seed=s).poses(tracks)[0].time_index for s in range(20)}
    assert len(offsets) > 1  # the seed moves the offset
    capped = PoseSampler(stride=1, max_poses=7, seed=1).poses(tracks)
    assert len(capped) == 7
    pose = capped[0]
    assert np.allclose(pose.origin, tracks.position[pose.track_index, pose.time_index])


def test_sample_patches_records_where_each_patch_came_from():
    scene = _scene()
    patches = sample_patches(scene, sampler=PoseSampler(stride=15))
    assert patches and all(p.scene == "toy" for p in patches)
    for p in patches:
        assert np.allclose(p.origin, scene.tracks.position[p.track_index, p.time_index])
        assert p.classes.tolist() == [ElementClass.DIVIDER]
        assert np.allclose(p.points[0, :, 1], 1.0)  # heading 0: the road is 1 m to the left


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"stride": 0}, "stride"), ({"min_speed": -1}, "min_speed"), ({"max_poses": 0}, "max_poses")],
)
def test_bad_sampler_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PoseSampler(**kwargs)
