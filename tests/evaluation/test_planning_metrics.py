"""Planning metrics after NAVSIM: hand-built scenes whose answers are known."""

from __future__ import annotations

import pytest
import torch

from mapdiffusion.evaluation.planning_metrics import (
    boxes_overlap,
    comfort,
    planning_metrics,
    red_light_crossed,
)

T = torch.arange(1, 9) * 0.5  # the plan's times (s)


def _lanes(*specs):
    """Straight lanes ``(y, direction)``: x from -60 to 120 m along +x (1) or -x (-1)."""
    x = torch.linspace(-60.0, 120.0, 19)
    lanes = [torch.stack([x if d > 0 else x.flip(0), torch.full_like(x, y)], -1) for y, d in specs]
    return torch.stack(lanes)[None], torch.ones(1, len(lanes), dtype=torch.bool)


def _history(speed=10.0):
    t = torch.arange(-20, 1) * 0.1
    return torch.stack([speed * t, torch.zeros_like(t)], -1)[None]


def _straight(speed=10.0, y=0.0):
    return torch.stack([speed * T, torch.full_like(T, y)], -1)[None]


def _score(plan, reference=None, agents=None, lanes=None, history=None, lights=None):
    lanes, lane_mask = lanes if lanes is not None else _lanes((0.0, 1), (3.5, 1))
    if agents is None:
        agents = dict(
            agents=torch.full((1, 1, 9, 2), 500.0),
            agent_heading=torch.zeros(1, 1, 9),
            agent_size=torch.tensor([[[4.5, 2.0]]]),
            agent_mask=torch.zeros(1, 1, 9, dtype=torch.bool),
        )
    return {
        k: float(v[0])
        for k, v in planning_metrics(
            plan,
            _straight() if reference is None else reference,
            _history() if history is None else history,
            lanes=lanes,
            lane_mask=lane_mask,
            lights=lights,
            **agents,
        ).items()
    }


def _agent(xy, heading=0.0):
    xy = (
        torch.as_tensor(xy, dtype=torch.float32).expand(9, 2)
        if torch.as_tensor(xy).dim() == 1
        else torch.as_tensor(xy)
    )
    return dict(
        agents=xy[None, None].float(),
        agent_heading=torch.full((1, 1, 9), heading),
        agent_size=torch.tensor([[[4.5, 2.0]]]),
        agent_mask=torch.ones(1, 1, 9, dtype=torch.bool),
    )


def test_driving_down_the_lane_scores_one():
    assert _score(_straight()) == pytest.approx(
        dict.fromkeys(["nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "epdms"], 1.0)
    )


def test_leaving_the_road_fails_dac():
    plan = _straight()
    plan[0, :, 1] = -torch.linspace(1.0, 8.0, 8)  # off to the right, 8 m from the lane
    s = _score(plan)
    assert s["dac"] == 0 and s["epdms"] == 0


def test_driving_into_a_parked_box_fails_nc():
    s = _score(_straight(), agents=_agent([20.0, 0.0]))
    assert s["nc"] == 0 and s["epdms"] == 0


def test_being_rear_ended_is_not_at_fault():
    t = torch.arange(9) * 0.5
    chaser = torch.stack([-8.0 + 14.0 * t, torch.zeros_like(t)], -1)  # from behind at 14 m/s
    s = _score(_straight(), agents=_agent(chaser))
    assert s["nc"] == 1


def test_wrong_way_driving_fails_ddc():
    s = _score(_straight(), lanes=_lanes((0.0, -1), (-3.5, 1)))
    assert s["ddc"] == 0 and s["dac"] == 1
    assert _score(_straight(), lanes=_lanes((0.0, 1)))["ddc"] == 1


def test_closing_on_a_stopped_car_fails_ttc_without_a_collision():
    # brake from 10 m/s to a stop at x = 6.5 m, 0.3 m short of a car parked at x = 11.5 m
    decel = 100 / (2 * 6.5)
    x = torch.where(T < 10 / decel, 10 * T - decel / 2 * T**2, torch.tensor(6.5))
    plan = torch.stack([x, torch.zeros_like(x)], -1)[None]
    s = _score(plan, agents=_agent([11.5 + 0.3, 0.0]))
    assert s["nc"] == 1 and s["ttc"] == 0


def test_a_metre_off_the_lane_centre_for_four_seconds_fails_lk():
    plan = _straight(y=1.0)
    plan[0, 0, 1] = 0.5
    s = _score(plan)
    assert s["lk"] == 0 and s["dac"] == 1
    assert _score(_straight(y=0.3))["lk"] == 1


def test_half_the_progress_scores_half_ep():
    s = _score(_straight(5.0), history=_history(5.0))
    assert s["ep"] == pytest.approx(0.5, abs=1e-4)
    assert s["epdms"] == pytest.approx((5 * 0.5 + 5 + 2 + 2) / 14, abs=1e-4)


def test_a_6_m_s3_jerk_fails_comfort_and_3_passes():
    # speed oscillating about 10 m/s: jerk amplitude A w^3, acceleration amplitude A w^2 < 2.4
    t = torch.arange(0, 61) * 0.1
    w = 2.73

    def signal(jerk):
        a = jerk / w**3
        return torch.stack([10 * t + a * torch.sin(w * t), torch.zeros_like(t)], -1)[None]

    assert comfort(signal(6.0), 0.1) == 0
    assert comfort(signal(3.0), 0.1) == 1


def test_hard_braking_fails_history_comfort():
    decel = 100 / (2 * 6.5)  # 7.7 m/s^2, past NAVSIM's 4.05
    x = torch.where(T < 10 / decel, 10 * T - decel / 2 * T**2, torch.tensor(6.5))
    assert _score(torch.stack([x, torch.zeros_like(x)], -1)[None])["hc"] == 0
    gentle = 10 * T - 0.5 * T**2  # 1 m/s^2
    assert _score(torch.stack([gentle, torch.zeros_like(T)], -1)[None])["hc"] == 1


def test_boxes_overlap_is_the_separating_axis_test():
    def box(x, y, yaw=0.0, length=4.0, w=2.0):
        import math

        c, s = math.cos(yaw), math.sin(yaw)
        pts = torch.tensor(
            [[length / 2, w / 2], [length / 2, -w / 2], [-length / 2, -w / 2], [-length / 2, w / 2]]
        )
        return pts @ torch.tensor([[c, s], [-s, c]]) + torch.tensor([x, y])

    assert boxes_overlap(box(0, 0), box(3.9, 0))
    assert not boxes_overlap(box(0, 0), box(4.1, 0))
    # rotated 45 degrees: the corner reaches further than the axis-aligned extent
    assert boxes_overlap(box(0, 0), box(3.4, 0, yaw=0.785))
    assert not boxes_overlap(box(0, 0), box(4.3, 0, yaw=0.785))


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="plan and reference"):
        _score(_straight(), reference=_straight()[:, :4])
    with pytest.raises(ValueError, match=r"agents must be \(1, A, 9, 2\)"):
        _score(_straight(), agents={**_agent([20.0, 0.0]), "agents": torch.zeros(1, 1, 8, 2)})
    bad = _straight()
    bad[0, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        _score(bad)


def test_an_oncoming_car_whose_heading_wraps_at_pi_is_no_collision():
    t = torch.arange(9) * 0.5
    # 3 m to the left: turned by 90 degrees between its steps it would reach into the ego's lane
    path = torch.stack([60.0 - 10.0 * t, torch.full_like(t, 3.0)], -1)
    for heading in (torch.full((9,), 3.13), torch.tensor([3.13, -3.13] * 4 + [3.13])):
        agent = {**_agent(path), "agent_heading": heading.expand(1, 1, 9).clone()}
        s = _score(_straight(), agents=agent)
        assert s["nc"] == 1 and s["ttc"] == 1, heading


def test_a_car_already_touching_at_t0_is_still_hit():
    # the logged speed now is 10 m/s, so the ego is not "stopped" at t = 0
    s = _score(_straight(8.0), agents=_agent([4.5, 0.0]))  # overlapping by 0.34 m now
    assert s["nc"] == 0


def test_plan_steps_must_divide_into_the_simulation_step():
    from mapdiffusion.evaluation.planning_metrics import PlanningMetricsConfig

    with pytest.raises(ValueError, match="whole multiple"):
        planning_metrics(
            _straight(),
            _straight(),
            _history(),
            **_agent([50.0, 50.0]),
            lanes=_lanes((0.0, 1))[0],
            lane_mask=_lanes((0.0, 1))[1],
            config=PlanningMetricsConfig(dt=0.25),
        )


def _light(x=20.0, y=0.0, heading=0.0, red_from=0):
    """One light whose stop point is at (x, y) on a lane heading ``heading``, red from plan step ``red_from``."""
    red = torch.zeros(1, 1, 8, dtype=torch.bool)
    red[..., red_from:] = True
    return (torch.tensor([[[x, y]]]), torch.tensor([[heading]]), red, torch.ones(1, 1, dtype=torch.bool))


def test_running_a_red_light_fails_tlc_and_everything_else_does_not():
    # 10 m/s straight on: the stop line at x = 20 m is crossed during the fourth step (1.5-2 s)
    got = _score(_straight(), lights=_light())
    assert got["tlc"] == 0.0 and got["epdms"] == 0.0 and got["nc"] == 1.0
    assert _score(_straight(), lights=_light(red_from=4))["tlc"] == 1.0  # green while crossing
    assert _score(_straight(), lights=_light(red_from=3))["tlc"] == 0.0
    assert _score(_straight(), lights=_light(heading=torch.pi))["tlc"] == 1.0  # the other direction
    assert _score(_straight(), lights=_light(y=3.5))["tlc"] == 1.0  # the next lane's light
    assert _score(_straight(), lights=_light(x=-3.0))["tlc"] == 1.0  # already past it
    stop = torch.stack([torch.clamp(10.0 * T, max=18.0), torch.zeros_like(T)], -1)[None]
    assert _score(stop, lights=_light())["tlc"] == 1.0  # stops before the line
    assert _score(_straight())["tlc"] == 1.0  # no light states: TLC = 1


def test_red_light_lights_must_agree_in_shape():
    stop, heading, red, mask = _light()
    with pytest.raises(ValueError, match=r"lights must be stop \(1, G, 2\)"):
        red_light_crossed(_straight(), stop, heading, red[..., :5], mask)
