"""Argoverse 2 track readers on synthetic sensor logs and forecasting scenarios."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.data import av2, av2_tracks
from mapdiffusion.data.schema import AgentType

pytest.importorskip("pyarrow")


def test_quaternion_matrix_is_a_yaw_rotation(synth):
    rot = av2_tracks._quat_to_matrix(synth.yaw_quaternion(np.array([0.0, 0.5, -2.0])))
    for r, yaw in zip(rot, [0.0, 0.5, -2.0], strict=True):
        c, s = np.cos(yaw), np.sin(yaw)
        assert np.allclose(r, [[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_finite_difference_uses_only_valid_neighbours():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    pos = np.zeros((1, 5, 2))
    pos[0, :, 0] = [0.0, 1.0, 99.0, 3.0, 4.0]  # step 2 is garbage and invalid
    valid = np.array([[True, True, False, True, True]])
    vel = av2_tracks.finite_difference_velocity(pos, valid, t)
    assert np.allclose(vel[0, :, 0], [10.0, 10.0, 0.0, 10.0, 10.0])
    isolated = av2_tracks.finite_difference_velocity(pos, np.array([[False, True, False, False, False]]), t)
    assert np.allclose(isolated, 0.0)


@pytest.mark.parametrize("with_ego_rows", [False, True])
def test_sensor_log_puts_cuboids_in_the_city_frame(tmp_path, synth, with_ego_rows):
    folder = synth.write_av2_sensor_log(tmp_path / "log", with_ego_rows=with_ego_rows)
    scene = av2.read_av2_sensor_log(folder)
    tracks = scene.tracks
    assert scene.name == "av2-sensor:log" and tracks.frame == scene.map.frame == "av2:city:PIT"
    assert tracks.num_steps == synth.NUM_STEPS
    assert np.allclose(np.diff(tracks.timestamps), 0.1)
    direction = np.array([np.cos(synth.EGO_YAW), np.sin(synth.EGO_YAW)])
    ego_path = synth.EGO_START + synth.EGO_SPEED * tracks.timestamps[:, None] * direction
    # the ego: one track, either added ("ego") or the EGO_VEHICLE rows
    assert tracks.track_ids[tracks.ego] == ("ego-uuid" if with_ego_rows else "ego")
    assert tracks.num_agents == 3
    assert np.allclose(tracks.position[tracks.ego], ego_path)
    assert np.allclose(tracks.heading[tracks.ego], synth.EGO_YAW)
    assert np.allclose(tracks.velocity[tracks.ego], synth.EGO_SPEED * direction)
    assert np.allclose(tracks.size[tracks.ego], av2_tracks.EGO_SIZE_M)
    # the car: fixed offset in the ego frame, missed at step 4
    car = tracks.index_of("car")
    c, s = np.cos(synth.EGO_YAW), np.sin(synth.EGO_YAW)
    offset = np.array([[c, -s], [s, c]]) @ synth.CAR_OFFSET
    valid = tracks.valid[car]
    assert valid.sum() == synth.NUM_STEPS - 1 and not valid[4]
    assert np.allclose(tracks.position[car][valid], (ego_path + offset)[valid])
    assert np.allclose(tracks.heading[car][valid], synth.EGO_YAW + 0.1)
    assert np.allclose(tracks.velocity[car][valid], synth.EGO_SPEED * direction)
    assert tracks.type[car] == AgentType.VEHICLE
    assert np.allclose(tracks.size[car], [4.5, 1.9, 1.5])
    # the bollard stands still in the city
    bollard = tracks.index_of("bollard")
    assert np.allclose(tracks.position[bollard], [60.0, 7.5])
    assert np.allclose(tracks.speed[bollard], 0.0, atol=1e-9)
    assert tracks.type[bollard] == AgentType.STATIC


def test_sensor_log_without_poses_for_annotations_is_refused(tmp_path, synth):
    import pyarrow as pa
    import pyarrow.feather as feather

    folder = synth.write_av2_sensor_log(tmp_path / "log")
    poses = feather.read_table(folder / "city_SE3_egovehicle.feather")
    feather.write_feather(poses.slice(0, 8), folder / "city_SE3_egovehicle.feather")
    with pytest.raises(ValueError, match="have no ego pose"):
        av2.read_av2_sensor_log(folder)
    (folder / "annotations.feather").unlink()
    with pytest.raises(FileNotFoundError, match="annotations"):
        av2_tracks.read_av2_sensor_tracks(folder, frame="x")
    assert pa  # imported for the feather writer


def test_forecasting_scenario(tmp_path, synth):
    folder = synth.write_av2_forecasting(tmp_path / "0a1e6f0a-synthetic")
    scene = av2.read_av2_forecasting_scenario(folder)
    tracks = scene.tracks
    assert scene.name == "av2-forecasting:0a1e6f0a"
    assert tracks.frame == scene.map.frame == "av2:city:ATX"  # "austin" -> ATX
    assert tracks.num_steps == 11 and np.allclose(np.diff(tracks.timestamps), 0.1)
    assert tracks.track_ids[tracks.ego] == "AV"
    car = tracks.index_of("42")
    assert tracks.valid[car].tolist() == [False, False] + [True] * 9
    assert np.allclose(tracks.position[car, 2], [30.0 + 6.0 * 0.2, 5.25])
    assert np.allclose(tracks.velocity[car][tracks.valid[car]], [6.0, 0.0])
    assert tracks.type[tracks.index_of("7")] == AgentType.PEDESTRIAN
    assert np.isnan(tracks.size).all()


def test_missing_columns_are_named(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = tmp_path / "scenario_bad.parquet"
    pq.write_table(pa.table({"track_id": ["a"]}), path)
    with pytest.raises(ValueError, match="lacks columns.*position_x"):
        av2_tracks.read_av2_forecasting_tracks(path)
