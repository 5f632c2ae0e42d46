"""Ego-centred planning samples."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.data.planning import PlanningConfig, concatenate_planning, scene_planning_samples
from mapdiffusion.data.sampling import PoseSampler
from mapdiffusion.data.schema import AgentType, ElementClass, MapData, Scene, Tracks

HEADING = 0.3
D = np.array([np.cos(HEADING), np.sin(HEADING)])
N = np.array([-np.sin(HEADING), np.cos(HEADING)])


def _scene(num_steps=80):
    """An ego at 5 m/s along HEADING; a car 3.5 m to its left at 6 m/s (invalid for a while);
    a truck 200 m away; a centreline under the ego and a divider beside it."""
    t = np.arange(num_steps) * 0.1
    ego = 100.0 + 5.0 * t[:, None] * D
    left = 100.0 + 3.5 * N + 6.0 * t[:, None] * D
    far = np.broadcast_to(100.0 + 200.0 * N, (num_steps, 2))
    valid = np.ones((3, num_steps), bool)
    valid[1, 70:75] = False
    tracks = Tracks(
        timestamps=t,
        position=np.stack([ego, left, far]),
        heading=np.full((3, num_steps), HEADING),
        velocity=np.stack([np.broadcast_to(v * D, (num_steps, 2)) for v in (5.0, 6.0, 0.0)]),
        valid=valid,
        type=[AgentType.VEHICLE, AgentType.VEHICLE, AgentType.VEHICLE],
        size=np.array([[4.6, 1.9], [np.nan, np.nan], [12.0, 2.5]]),
        track_ids=["ego", "left", "far"],
        frame="f",
        ego=0,
    )
    lane = np.stack([100 + s * D for s in (-100.0, 300.0)])
    divider = lane + 1.75 * N
    return Scene(
        MapData([lane, divider], [ElementClass.CENTERLINE, ElementClass.DIVIDER], "f", "x"), tracks, "toy"
    )


CFG = PlanningConfig(max_agents=4, sampler=PoseSampler(stride=1, min_speed=1.0))


def _ego_samples():
    s = scene_planning_samples(_scene(), CFG)
    ego = np.flatnonzero(np.abs(s.ego_history[:, 0, 1]) < 1e-3)  # the ego track's samples
    return s, ego


def test_the_ego_frame_history_future_and_agents():
    s, ego = _ego_samples()
    assert len(ego) and s.ego_history.shape[1:] == (21, 2) and s.ego_future.shape[1:] == (8, 2)
    i = ego[s.agents_future_mask[ego, 0].all(-1)][0]  # a sample the left car is seen all along
    assert np.allclose(s.ego_history[i, -1], 0.0, atol=1e-4)
    assert np.allclose(s.ego_future[i, :, 0], 2.5 * np.arange(1, 9), atol=1e-3)  # 5 m/s, 0.5 s steps
    assert np.allclose(s.ego_size[i], [4.6, 1.9]) and np.allclose(s.ego_history_heading[i], 0.0, atol=1e-6)
    # the left car: 3.5 m to the left now, 1 m/s faster; the far truck is beyond the radius
    assert s.agents_future_mask[i, 0].all() and not s.agents_future_mask[i, 1:].any()
    assert np.isclose(s.agents_future[i, 0, 0, 1], 3.5, atol=1e-3) and s.agents_future[i, 0, 0, 0] >= 2.0
    assert np.allclose(np.diff(s.agents_future[i, 0, :, 0]), 3.0, atol=1e-3)
    assert np.allclose(s.agent_size[i, 0], [4.5, 2.0])  # unknown size -> a car's
    assert np.allclose(s.agents_future_heading[i, 0], 0.0, atol=1e-6)


def test_unobserved_agent_steps_are_masked_and_zero():
    s, ego = _ego_samples()
    # the ego samples' futures cross the left car's gap (log steps 70-74)
    gaps = ~s.agents_future_mask[ego, 0]
    assert gaps.any() and s.agents_future_mask[ego, 0].any()
    assert np.all(s.agents_future[ego, 0][gaps] == 0.0) and np.all(
        s.agents_future_heading[ego, 0][gaps] == 0.0
    )


def test_the_lane_crop_is_longer_than_the_model_crop_and_holds_centrelines_only():
    s, ego = _ego_samples()
    i = ego[0]
    assert set(np.unique(s.classes[i][s.gt_mask[i]])) == {
        int(ElementClass.CENTERLINE),
        int(ElementClass.DIVIDER),
    }
    lane = s.lanes[i][s.lane_mask[i]]
    assert (
        len(lane) == 1 and lane[0, :, 0].max() > 90.0 and s.gt[i][s.gt_mask[i]][..., 0].max() <= 40.0 + 1e-3
    )


def test_poses_need_a_whole_history_and_future():
    short = _scene(num_steps=25)  # 2 s history + 4 s future need 61 steps
    assert scene_planning_samples(short, CFG) is None


def test_concatenate_pads_element_slots():
    s, _ = _ego_samples()
    both = concatenate_planning([s, s])
    assert len(both) == 2 * len(s)
    with pytest.raises(ValueError, match="at least one"):
        concatenate_planning([])


@pytest.mark.parametrize(
    "kw, match", [({"future_steps": 0}, "future_steps"), ({"agent_radius": 0.0}, "agent_radius")]
)
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        PlanningConfig(**kw)


def test_real_scenes_give_samples(shared_data):
    from mapdiffusion.data import discover_scenes, split_scenes

    refs = [r for r in split_scenes(discover_scenes(shared_data), "test") if r.name.startswith("womd")][:1]
    s = scene_planning_samples(refs[0].load(), PlanningConfig())
    assert s is not None and len(s) > 0
    assert np.median(s.ego_future[:, -1, 0]) > 5.0 and np.median(np.abs(s.ego_future[:, -1, 1])) < 3.0
    assert s.agents_future_mask.any()


def test_traffic_lights_are_in_the_ego_frame_on_the_plan_steps():
    import dataclasses

    from mapdiffusion.data.schema import SignalState, TrafficLights

    scene = _scene()
    stop = 100.0 + 50.0 * D  # on the centreline, ahead
    state = np.full((1, scene.tracks.num_steps), int(SignalState.GO))
    state[0, 40:] = int(SignalState.STOP)
    lights = TrafficLights(lane_ids=["lane"], state=state, stop_point=stop[None])
    lit = Scene(dataclasses.replace(scene.map, element_ids=["lane", "divider"]), scene.tracks, "toy", lights)
    s = scene_planning_samples(lit, CFG)
    i = int(np.flatnonzero(np.abs(s.ego_history[:, 0, 1]) < 1e-3)[0])  # an ego-track sample
    assert s.light_mask[i, 0] and not s.light_mask[i, 1:].any()
    # the ego drives along the lane at 5 m/s from (100, 100) + 5 t D: the stop point is 50 - 5 t ahead
    t_now = 20 + i * CFG.sampler.stride  # the pose's log step (stride 1, the ego track's poses first)
    assert np.allclose(s.light_stop[i, 0], [50.0 - 5.0 * t_now * 0.1, 0.0], atol=1e-3)
    assert abs(s.light_heading[i, 0]) < 1e-5
    steps = t_now + 5 * np.arange(1, 9)
    np.testing.assert_array_equal(s.light_red[i, 0], steps >= 40)
    # without light states (or without element ids) every light slot is masked
    assert not scene_planning_samples(scene, CFG).light_mask.any()
