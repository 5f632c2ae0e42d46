"""Trajectory-prediction metrics on hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch

from mapdiffusion.evaluation.prediction_metrics import prediction_metrics, trajectory_headings


def _line(speed, steps=4, lateral=0.0):
    t = torch.arange(1, steps + 1, dtype=torch.float64)
    return torch.stack([speed * t, torch.full_like(t, lateral)], -1)


def test_hand_computed_min_ade_fde_and_miss_rate():
    future = _line(1.0)[None]  # (1, 4, 2): 1, 2, 3, 4 m along x
    modes = torch.stack([_line(1.0, lateral=1.0), _line(1.0, lateral=3.0), _line(2.0)])[None]
    mask = torch.ones(1, 4, dtype=torch.bool)
    heading = torch.zeros(1, 4, dtype=torch.float64)
    m = prediction_metrics(modes, future, mask, heading)
    assert m["minADE"] == pytest.approx(1.0)  # mode 0 is 1 m off everywhere
    assert m["minFDE"] == pytest.approx(1.0)
    assert m["MR"] == 0.0
    # mode 2 (twice as fast) has heading 0 everywhere; modes 0/1 start with a lateral jump
    assert m["minAHE"] == pytest.approx(0.0)
    assert m["minFHE"] == pytest.approx(0.0)
    far = prediction_metrics(modes + torch.tensor([0.0, 5.0], dtype=torch.float64), future, mask, heading)
    assert far["MR"] == 1.0


def test_min_fde_is_minimised_separately_from_min_ade_and_masked_steps_are_ignored():
    future = _line(1.0)[None]
    a = _line(1.0).clone()
    a[-1, 1] = 6.0  # good everywhere but the end: ADE 1.5, FDE 6
    b = _line(1.0) + torch.tensor([0.0, 2.0], dtype=torch.float64)  # 2 m off everywhere
    modes = torch.stack([a, b])[None]
    mask = torch.ones(1, 4, dtype=torch.bool)
    heading = torch.zeros(1, 4, dtype=torch.float64)
    m = prediction_metrics(modes, future, mask, heading)
    assert m["minADE"] == pytest.approx(1.5)  # mode a
    assert m["minFDE"] == pytest.approx(2.0)  # mode b
    mask[0, -1] = False  # the last step unobserved: the final step is step 3
    m = prediction_metrics(modes, future, mask, heading)
    assert m["minADE"] == pytest.approx(0.0)
    assert m["minFDE"] == pytest.approx(0.0)


def test_heading_errors_in_degrees():
    future = _line(1.0)[None]
    mask = torch.ones(1, 4, dtype=torch.bool)
    heading = torch.full((1, 4), math.pi / 2, dtype=torch.float64)  # the truth faces +y
    m = prediction_metrics(_line(1.0)[None, None], future, mask, heading)
    assert m["minAHE"] == pytest.approx(90.0)
    assert m["minFHE"] == pytest.approx(90.0)
    # angles wrap: a heading of 0 against a truth of -20 deg is 20 deg off
    m = prediction_metrics(
        _line(1.0)[None, None], future, mask, torch.full((1, 4), -0.349066, dtype=torch.float64)
    )
    assert m["minAHE"] == pytest.approx(20.0, abs=1e-3)


def test_headings_follow_displacements_and_standing_modes_keep_theirs():
    traj = torch.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [0.0, 1.0]])
    h = trajectory_headings(traj)
    torch.testing.assert_close(h, torch.tensor([0.0, math.pi / 2, math.pi / 2, math.pi]))
    standing = trajectory_headings(torch.zeros(3, 2), start_heading=0.7)
    torch.testing.assert_close(standing, torch.full((3,), 0.7))


def test_scenes_without_future_are_left_out_and_bad_shapes_raise():
    future = torch.stack([_line(1.0), _line(1.0)])
    mask = torch.ones(2, 4, dtype=torch.bool)
    mask[1] = False
    modes = torch.stack([_line(1.0)[None], _line(50.0)[None]])
    m = prediction_metrics(modes, future, mask, torch.zeros(2, 4))
    assert m["count"] == 1 and m["minADE"] == 0.0
    empty = prediction_metrics(modes, future, torch.zeros(2, 4, dtype=torch.bool), torch.zeros(2, 4))
    assert empty["count"] == 0 and math.isnan(empty["minADE"])
    with pytest.raises(ValueError, match="future must have shape"):
        prediction_metrics(modes, future[:, :3], mask, torch.zeros(2, 4))
    with pytest.raises(ValueError, match="trajectories"):
        prediction_metrics(modes[0], future, mask, torch.zeros(2, 4))
    with pytest.raises(TypeError, match="future_mask must be bool"):
        prediction_metrics(modes, future, mask.float(), torch.zeros(2, 4))
