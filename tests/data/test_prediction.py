"""Agent-centred prediction samples."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.data.patches import PatchConfig
from mapdiffusion.data.prediction import (
    PredictionConfig,
    concatenate_samples,
    prediction_samples,
    scene_samples,
    turn_ahead,
    turning,
)
from mapdiffusion.data.sampling import PoseSampler
from mapdiffusion.data.schema import AgentType, ElementClass, MapData, Scene, Tracks


def _scene(num_steps=60, heading=0.3):
    """One car driving straight at 5 m/s along ``heading`` beside a divider, the last 5 steps invalid."""
    t = np.arange(num_steps) * 0.1
    direction = np.array([np.cos(heading), np.sin(heading)])
    position = (100.0 + 5.0 * t[:, None] * direction)[None]
    valid = np.ones((1, num_steps), bool)
    valid[0, -5:] = False
    tracks = Tracks(
        timestamps=t,
        position=position,
        heading=np.full((1, num_steps), heading),
        velocity=np.broadcast_to(5.0 * direction, (1, num_steps, 2)).copy(),
        valid=valid,
        type=[AgentType.VEHICLE],
        size=np.ones((1, 2)),
        track_ids=["car"],
        frame="f",
    )
    normal = np.array([-np.sin(heading), np.cos(heading)])
    line = np.stack([100 + s * direction + 2.0 * normal for s in (-100.0, 200.0)])
    return Scene(MapData([line], [ElementClass.DIVIDER], "f", "x"), tracks, "toy")


CONFIG = PredictionConfig(
    history_steps=10, future_steps=20, min_future=10, sampler=PoseSampler(stride=1, min_speed=1.0)
)


def test_samples_are_in_the_agent_frame():
    s = scene_samples(_scene(), CONFIG)
    assert s is not None
    # now at the origin, history behind along -x, future ahead along +x, headings 0
    np.testing.assert_allclose(s.history[:, -1], 0.0, atol=1e-5)
    np.testing.assert_allclose(s.history[:, 0], [[-5.0, 0.0]] * len(s), atol=1e-4)
    np.testing.assert_allclose(s.history_heading, 0.0, atol=1e-6)
    first = s.future[:, 0]
    np.testing.assert_allclose(first, [[0.5, 0.0]] * len(s), atol=1e-4)
    np.testing.assert_allclose(s.future_heading[s.future_mask], 0.0, atol=1e-6)
    # the divider, 2 m to the left of the track, lies at y = 2 in every patch
    pts = s.gt[s.gt_mask]
    np.testing.assert_allclose(pts[..., 1], 2.0, atol=1e-4)
    assert (s.classes[s.gt_mask] == ElementClass.DIVIDER).all()


def test_history_must_be_complete_and_future_is_masked_not_invented():
    s = scene_samples(_scene(), CONFIG)
    steps = {int(round(float(-h[0, 0]) / 0.5)) for h in s.history}
    assert steps == {10}  # every sample has its whole 1 s history
    # 60 steps, the last 5 invalid: now ranges over [10, 44] (>= 10 valid future steps)
    assert len(s) == 35
    assert s.future_mask[:, :10].all()
    assert not s.future_mask.all()
    assert (s.future[~s.future_mask] == 0).all()
    counts = s.future_mask.sum(1)
    assert counts.min() == 10 and counts.max() == 20


def test_step_subsamples_and_max_per_scene_is_a_seeded_subset():
    cfg = PredictionConfig(history_steps=5, future_steps=10, step=2, min_future=5, sampler=CONFIG.sampler)
    s = scene_samples(_scene(), cfg)
    np.testing.assert_allclose(s.history[:, 0], [[-5.0, 0.0]] * len(s), atol=1e-4)  # 5 steps of 0.2 s
    few = PredictionConfig(**{**CONFIG.__dict__, "max_per_scene": 7})
    a, b = scene_samples(_scene(), few, seed=3), scene_samples(_scene(), few, seed=3)
    assert len(a) == 7
    np.testing.assert_array_equal(a.future, b.future)


def test_a_scene_without_qualifying_poses_gives_none():
    cfg = PredictionConfig(history_steps=70, future_steps=20, sampler=CONFIG.sampler)
    assert scene_samples(_scene(), cfg) is None


def test_concatenate_pads_element_slots():
    a = scene_samples(_scene(), CONFIG)
    b = a.subset(np.arange(3))
    b = type(b)(
        **{
            **b.__dict__,
            "gt": np.pad(b.gt, ((0, 0), (0, 2), (0, 0), (0, 0)))[:, :3],
            "gt_mask": np.pad(b.gt_mask, ((0, 0), (0, 2)))[:, :3],
            "classes": np.pad(b.classes, ((0, 0), (0, 2)))[:, :3],
        }
    )
    both = concatenate_samples([a, b])
    assert len(both) == len(a) + 3
    assert both.gt.shape[1] == 3
    assert not both.gt_mask[: len(a), 1:].any()
    with pytest.raises(ValueError, match="at least one"):
        concatenate_samples([])


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(history_steps=0), "history_steps"),
        (dict(future_steps=0), "future_steps"),
        (dict(min_future=40), "min_future"),
        (dict(max_per_scene=0), "max_per_scene"),
    ],
)
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        PredictionConfig(**kw)


def test_real_scenes_give_samples_near_lanes(shared_data):
    from mapdiffusion.data import discover_scenes, split_scenes

    refs = split_scenes(discover_scenes(shared_data), "test")
    cfg = PredictionConfig(patch=PatchConfig(), sampler=PoseSampler(stride=10, min_speed=2.0))
    s = prediction_samples(refs[-1:], cfg)
    assert len(s) > 10
    assert s.history.shape[1:] == (21, 2) and s.future.shape[1:] == (30, 2)
    # the agent frame: history behind (x < 0), future ahead (x > 0), both with small lateral drift
    assert np.median(s.history[:, 0, 0]) < -2.0
    assert np.median(s.future[s.future_mask][:, 0]) > 2.0
    assert np.median(np.abs(s.future[:, 0, 1])) < 0.5


def test_turning_reads_the_heading_at_the_last_valid_future_step():
    samples = scene_samples(_scene(), PredictionConfig(history_steps=5, future_steps=10, min_future=5))
    n = len(samples)
    assert n > 3 and not turning(samples).any()  # a straight drive
    heading = samples.future_heading.copy()
    mask = samples.future_mask.copy()
    heading[0, -1] = np.deg2rad(45.0)  # turns left by 45°
    heading[1, -1], mask[1, -1] = np.deg2rad(90.0), False  # the turn is at a masked step: ignored
    heading[2, :] = np.deg2rad(-170.0)  # a U-turn, wrapped
    mask[3, :] = False  # no valid future
    edited = samples.subset(np.arange(n))
    object.__setattr__(edited, "future_heading", heading)
    object.__setattr__(edited, "future_mask", mask)
    flags = turning(edited)
    assert flags[:4].tolist() == [True, False, True, False]
    assert turning(edited, min_turn_deg=50.0)[:3].tolist() == [False, False, True]


def test_turn_ahead_keeps_the_turns_whose_history_is_straight():
    samples = scene_samples(_scene(), PredictionConfig(history_steps=5, future_steps=10, min_future=5))
    edited = samples.subset(np.arange(len(samples)))
    heading = edited.future_heading.copy()
    history = edited.history_heading.copy()
    heading[0, -1] = heading[1, -1] = np.deg2rad(45.0)  # both turn ahead
    history[1, 0] = np.deg2rad(-20.0)  # but sample 1 was already turning 0.5 s ago
    object.__setattr__(edited, "future_heading", heading)
    object.__setattr__(edited, "history_heading", history)
    flags = turn_ahead(edited)
    assert flags[:3].tolist() == [True, False, False]
    assert turn_ahead(edited, max_history_turn_deg=30.0)[:2].tolist() == [True, True]
