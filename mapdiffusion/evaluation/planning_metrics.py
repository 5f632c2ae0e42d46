"""Planning metrics after NAVSIM's PDMS / EPDMS, on open-loop plans over real vector maps.

The definitions and constants follow NAVSIM v2 (autonomousvision/navsim; the files are cited in
``docs/research/navsim_metrics.md``): ``scoring/pdm_scorer.py`` (weights, thresholds),
``scoring/pdm_comfort_metrics.py`` (comfort bounds) and ``scoring/pdm_scorer_utils.py``
(collision types). What is simplified, and why:

* **No simulation.** NAVSIM tracks the plan with an LQR controller on a kinematic bicycle; here
  the plan's poses are linearly interpolated to 0.1 s and scored as they are (comfort on the
  plan's own steps, see :func:`comfort`). Headings come from the direction of motion (the last
  one is kept while stopped).
* **Drivable area from the lane centrelines.** These maps have no drivable-area polygons: a
  point is drivable when it lies within ``drivable_margin`` of a lane centreline (the union of
  corridors around the lanes).
* **Oncoming traffic** is an ego centre on no lane corridor whose direction agrees with the
  ego's heading within 90° (NAVSIM: on no on-route lane polygon).
* **Ego progress** is normalised by the logged future (NAVSIM: by the PDM-Closed planner's
  progress), along the logged future's path.
* **Lane keeping** measures the distance to the nearest lane centreline (NAVSIM: to the route
  centreline), and no step is skipped as an intersection (the maps do not mark them).
* **Collisions**: every agent is a vehicle, pedestrian or cyclist (score 0 when at fault); these
  data have no static objects, so the 0.5 case does not arise. A *lateral* collision is at fault
  when the ego is outside the drivable area or on no lane corridor that agrees with its heading
  (NAVSIM: in multiple lanes or off the drivable area).
* **Now**: the ego's speed at t = 0 is its logged speed (the last history step), an agent's
  the speed of its first plan interval; an overlap at t = 0 is classified like any other.
  TTC ignores an agent from the first hit that is no infraction on, and the agents NC ignored.
* **A scene without lanes** scores DAC = LK = 0 (no point is drivable); leave such scenes out.
* **Traffic lights** (where the data has their states: WOMD): TLC is 0 when the ego's centre
  crosses a red light's stop line forwards (along the controlled lane's direction) during a plan
  step in which the light is red (NAVSIM: the ego polygon meets a lane connector with a red
  light). The stop line is ``STOP_LINE_HALF_WIDTH_M`` to each side of the stop point, across the
  lane; an ego already past the line at t = 0 does not cross it. Without light states TLC = 1.
  The logged WOMD futures themselves cross a red line in 3 of 714 samples (60 scenes; a right
  turn on red is legal there after a stop); NAVSIM's human filter, which would excuse them, is
  not applied.
* **Left out**: extended comfort (it compares consecutive frames' plans; its weight is dropped, as NAVSIM does
  for a frame without a neighbour). The human-penalty filter is not applied.

``EPDMS = NC · DAC · DDC · TLC · (5·EP + 5·TTC + 2·LK + 2·HC) / 14``.

Shapes: ``B`` scenes, ``F`` plan steps of ``dt`` s after now (the ego is at the origin now,
heading along +x), ``A`` other agents, ``N`` lanes of ``P`` points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mapdiffusion.models.angles import wrap_angle

# NAVSIM v2 scoring/pdm_scorer.py, PDMScorerConfig
WEIGHTS = {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0}  # ec (2) is left out
DDC_HORIZON_S = 1.0  # driving_direction_horizon
DDC_COMPLIANT_M = 2.0  # driving_direction_compliance_threshold
DDC_VIOLATION_M = 6.0  # driving_direction_violation_threshold
STOPPED_SPEED = 5e-3  # stopped_speed_threshold (m/s)
TTC_LOOKAHEAD_S = (0.0, 0.3, 0.6, 0.9)  # arange(0, future_collision_horizon_window * 10, 3) * 0.1
PROGRESS_MIN_M = 5.0  # progress_distance_threshold
LANE_DEVIATION_M = 0.5  # lane_keeping_deviation_limit
LANE_KEEPING_S = 2.0  # lane_keeping_horizon_window
# scoring/pdm_scorer_utils.py get_collision_type; nuplan is_agent_ahead / is_agent_behind
EGO_STOPPED_SPEED = 5e-2
AHEAD_DEG, BEHIND_DEG = 20.0, 150.0
# scoring/pdm_comfort_metrics.py
MIN_LON_ACCEL, MAX_LON_ACCEL = -4.05, 2.40
MAX_ABS_LAT_ACCEL = 4.89
MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_RATE = 0.95
MAX_ABS_YAW_ACCEL = 1.93
HISTORY_COMFORT_S = 1.5  # metric_cache_processor get_ego_past_trajectory(0, 1.5)
SIM_DT = 0.1
STOP_LINE_HALF_WIDTH_M = 2.0  # half a lane's width: the data give a stop point, not a line


@dataclass(frozen=True)
class PlanningMetricsConfig:
    """Args:
    dt: seconds between plan steps (NAVSIM's 0.5).
    history_dt: seconds between history rows.
    drivable_margin: a point within this of a lane centreline is drivable (m).
    ego_size: (length, width) of the ego box when none is given (m; nuPlan's Pacifica is
        5.18 x 2.30).
    """

    dt: float = 0.5
    history_dt: float = 0.1
    drivable_margin: float = 2.5
    ego_size: tuple[float, float] = (5.18, 2.30)


def _interp(x: torch.Tensor, factor: int) -> torch.Tensor:
    """``(B, T, D)`` → ``(B, (T - 1)·factor + 1, D)`` by linear interpolation in time."""
    if factor == 1:
        return x
    a, b = x[:, :-1], x[:, 1:]
    w = torch.arange(factor, dtype=x.dtype, device=x.device)[None, None, :, None] / factor
    out = (a[:, :, None] + w * (b - a)[:, :, None]).flatten(1, 2)
    return torch.cat([out, x[:, -1:]], 1)


def _headings(xy: torch.Tensor) -> torch.Tensor:
    """``(B, T)`` direction of motion into each step (rad); the first is 0 (now), stops keep the last."""
    d = xy[:, 1:] - xy[:, :-1]
    moving = d.norm(dim=-1) > 1e-4
    ang = torch.atan2(d[..., 1], d[..., 0])
    out = [torch.zeros_like(xy[:, 0, 0])]
    for t in range(d.shape[1]):
        out.append(torch.where(moving[:, t], ang[:, t], out[-1]))
    return torch.stack(out, 1)


def _corners(xy: torch.Tensor, yaw: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 2)`` corners (front-left, front-right, rear-right, rear-left) of boxes."""
    signs = torch.tensor([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=xy.dtype, device=xy.device)
    local = signs * size[..., None, :] / 2
    c, s = yaw.cos()[..., None], yaw.sin()[..., None]
    x, y = local[..., 0], local[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1) + xy[..., None, :]


def boxes_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Separating-axis test of convex quadrilaterals ``(..., 4, 2)``; True where they overlap."""
    hit = torch.ones(a.shape[:-2], dtype=torch.bool, device=a.device)
    for poly in (a, b):
        edges = torch.roll(poly, -1, dims=-2) - poly
        axes = torch.stack([-edges[..., 1], edges[..., 0]], -1)  # (..., 4, 2) normals
        pa = torch.einsum("...vc,...kc->...vk", a, axes)
        pb = torch.einsum("...vc,...kc->...vk", b, axes)
        sep = (pa.max(-2).values < pb.min(-2).values) | (pb.max(-2).values < pa.min(-2).values)
        hit &= ~sep.any(-1)
    return hit


def _lane_geometry(points: torch.Tensor, lanes: torch.Tensor, lane_mask: torch.Tensor):
    """Distance (m) from ``points`` ``(B, T, Q, 2)`` to every lane segment and the segments' unit
    directions: ``(B, T, Q, S)`` and ``(B, S, 2)``, +inf for padded lanes."""
    a, b = lanes[:, :, :-1].flatten(1, 2), lanes[:, :, 1:].flatten(1, 2)  # (B, S, 2)
    valid = lane_mask[:, :, None].expand(-1, -1, lanes.shape[2] - 1).flatten(1)
    ab = b - a
    length2 = (ab * ab).sum(-1).clamp(min=1e-9)
    p = points[..., None, :]  # (B, T, Q, 1, 2)
    u = (((p - a[:, None, None]) * ab[:, None, None]).sum(-1) / length2[:, None, None]).clamp(0, 1)
    d = (p - (a[:, None, None] + u[..., None] * ab[:, None, None])).norm(dim=-1)
    d = d.masked_fill(~valid[:, None, None], math.inf)
    direction = ab / length2.sqrt()[..., None]
    return d, direction


def _ratio(name: str, a: float, b: float) -> int:
    r = round(a / b)
    if r < 1 or abs(r * b - a) > 1e-6:
        raise ValueError(f"{name} must be a whole multiple of {b} s, got {a} s")
    return r


def _rolling_sum(x: torch.Tensor, window: int) -> torch.Tensor:
    c = F.pad(x.cumsum(1), (window, 0))
    return c[:, window:] - c[:, :-window]


def _longest_run(flags: torch.Tensor) -> torch.Tensor:
    run = torch.zeros_like(flags[:, 0], dtype=torch.long)
    best = run.clone()
    for t in range(flags.shape[1]):
        run = torch.where(flags[:, t], run + 1, torch.zeros_like(run))
        best = torch.maximum(best, run)
    return best


def _derivative(x: torch.Tensor, dt: float) -> torch.Tensor:
    """Central differences along dim 1 (one-sided at the ends)."""
    return torch.gradient(x, spacing=dt, dim=1)[0]


def comfort(xy: torch.Tensor, dt: float) -> torch.Tensor:
    """``(B,)`` 1 where every NAVSIM comfort bound holds along the positions ``(B, T, 2)`` at ``dt`` s.

    Accelerations, jerk, yaw rate and yaw acceleration are central differences of the samples
    (NAVSIM differentiates the tracked 0.1 s states with Savitzky-Golay filters; differencing a
    0.5 s plan's linear interpolation instead would turn every speed change into a spike).
    """
    v = _derivative(xy, dt)
    raw = torch.atan2(v[..., 1], v[..., 0])
    moving = v.norm(dim=-1) > 0.5  # below 0.5 m/s the direction of motion is noise: hold it
    held = [torch.where(moving[:, 0], raw[:, 0], torch.zeros_like(raw[:, 0]))]
    for t in range(1, raw.shape[1]):
        step = wrap_angle(raw[:, t] - held[-1])
        held.append(torch.where(moving[:, t], held[-1] + step, held[-1]))
    yaw = torch.stack(held, 1)  # unwrapped
    acc = _derivative(v, dt)
    heading = torch.stack([yaw.cos(), yaw.sin()], -1)
    normal = torch.stack([-yaw.sin(), yaw.cos()], -1)
    lon = (acc * heading).sum(-1)
    lat = (acc * normal).sum(-1)
    jerk = _derivative(acc, dt)
    lon_jerk = _derivative(lon, dt)
    rate = _derivative(yaw, dt)
    yaw_acc = _derivative(rate, dt)
    ok = (
        (lon > MIN_LON_ACCEL).all(1)
        & (lon < MAX_LON_ACCEL).all(1)
        & (lat.abs() < MAX_ABS_LAT_ACCEL).all(1)
        & (jerk.norm(dim=-1) < MAX_ABS_MAG_JERK).all(1)
        & (lon_jerk.abs() < MAX_ABS_LON_JERK).all(1)
        & (rate.abs() < MAX_ABS_YAW_RATE).all(1)
        & (yaw_acc.abs() < MAX_ABS_YAW_ACCEL).all(1)
    )
    return ok.to(xy.dtype)


def red_light_crossed(
    plan: torch.Tensor, stop: torch.Tensor, heading: torch.Tensor, red: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """``(B,)`` True where the ego's centre crosses a red light's stop line forwards.

    The path is the origin then the plan's points; step ``k`` is the segment into point ``k``.
    A stop line runs across its lane at the stop point, ``STOP_LINE_HALF_WIDTH_M`` to each side.

    Shapes:
        plan ``(B, F, 2)`` m; stop ``(B, G, 2)`` m, heading ``(B, G)`` rad (the controlled lane's
        direction at the stop point), red ``(B, G, F)`` bool (red during each plan step), mask
        ``(B, G)`` bool (real lights).

    Raises:
        ValueError: shapes that do not agree.
    """
    b, f, _ = plan.shape
    g = stop.shape[1] if stop.dim() == 3 else -1
    if stop.shape != (b, g, 2) or heading.shape != (b, g) or red.shape != (b, g, f) or mask.shape != (b, g):
        raise ValueError(
            f"lights must be stop ({b}, G, 2), heading ({b}, G), red ({b}, G, {f}) and mask ({b}, G), got "
            f"{tuple(stop.shape)}, {tuple(heading.shape)}, {tuple(red.shape)}, {tuple(mask.shape)}"
        )
    path = torch.cat([plan.new_zeros(b, 1, 2), plan], 1)[:, None]  # (B, 1, F + 1, 2)
    rel = path - stop[:, :, None].to(plan.dtype)
    c, s_ = heading.cos()[..., None].to(plan.dtype), heading.sin()[..., None].to(plan.dtype)
    along = c * rel[..., 0] + s_ * rel[..., 1]  # (B, G, F + 1)
    across = -s_ * rel[..., 0] + c * rel[..., 1]
    a0, a1, y0, y1 = along[..., :-1], along[..., 1:], across[..., :-1], across[..., 1:]
    forwards = (a0 < 0) & (a1 >= 0)
    share = (-a0 / (a1 - a0).where(forwards, torch.ones_like(a1))).clamp(0, 1)
    on_line = (y0 + share * (y1 - y0)).abs() <= STOP_LINE_HALF_WIDTH_M
    return (forwards & on_line & red.bool() & mask.bool()[..., None]).flatten(1).any(-1)


def planning_metrics(
    plan: torch.Tensor,
    reference: torch.Tensor,
    history: torch.Tensor,
    agents: torch.Tensor,
    agent_heading: torch.Tensor,
    agent_size: torch.Tensor,
    agent_mask: torch.Tensor,
    lanes: torch.Tensor,
    lane_mask: torch.Tensor,
    config: PlanningMetricsConfig | None = None,
    ego_size: torch.Tensor | None = None,
    lights: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """Per-scene NC, DAC, DDC, TLC, EP, TTC, LK, HC and EPDMS (see the module docstring).

    Args:
        plan: the planned ego positions after now (m, ego frame).
        reference: the logged ego future, same steps (the EP normaliser and its path).
        history: the ego's past positions, last row now (m), at ``config.history_dt``.
        agents: other agents' positions now and at the plan's steps; agent_heading (rad),
            agent_size (length, width; m), agent_mask (observed).
        lanes: lane centrelines (m), lane_mask: real lanes.
        ego_size: ``(B, 2)`` (length, width) of the ego (m); ``config.ego_size`` when None.
        lights: ``(stop, heading, red, mask)``, the traffic lights for TLC (see
            :func:`red_light_crossed`); TLC = 1 when None.

    Shapes:
        plan / reference ``(B, F, 2)``; history ``(B, H + 1, 2)``; agents ``(B, A, F + 1, 2)``,
        agent_heading / agent_mask ``(B, A, F + 1)``, agent_size ``(B, A, 2)``; lanes ``(B, N, P, 2)``,
        lane_mask ``(B, N)``. Returns ``{name: (B,)}``.

    Raises:
        ValueError: shapes that do not agree, or a non-finite plan.
    """
    cfg = config or PlanningMetricsConfig()
    b, f, _ = plan.shape
    if plan.dim() != 3 or plan.shape[-1] != 2 or reference.shape != plan.shape:
        raise ValueError(
            f"plan and reference must have the same shape (B, F, 2) m, got {tuple(plan.shape)} and {tuple(reference.shape)}"
        )
    if not torch.isfinite(plan).all() or not torch.isfinite(reference).all():
        raise ValueError("plan and reference must be finite")
    a = agents.shape[1]
    if (
        agents.shape != (b, a, f + 1, 2)
        or agent_heading.shape != (b, a, f + 1)
        or agent_mask.shape != (b, a, f + 1)
        or agent_size.shape != (b, a, 2)
    ):
        raise ValueError(
            f"agents must be ({b}, A, {f + 1}, 2) (now and the plan's steps) with agent_heading / agent_mask "
            f"({b}, A, {f + 1}) and agent_size ({b}, A, 2), "
            f"got {tuple(agents.shape)}, {tuple(agent_heading.shape)}, {tuple(agent_mask.shape)}, {tuple(agent_size.shape)}"
        )
    if lanes.dim() != 4 or lanes.shape[0] != b or lane_mask.shape != lanes.shape[:2]:
        raise ValueError(
            f"lanes must be ({b}, N, P, 2) with lane_mask ({b}, N), got {tuple(lanes.shape)}, {tuple(lane_mask.shape)}"
        )
    if history.dim() != 3 or history.shape[0] != b:
        raise ValueError(f"history must have shape ({b}, H + 1, 2) m, got {tuple(history.shape)}")
    dtype = plan.dtype
    reference, history, agents, agent_heading, agent_size, lanes = (
        x.to(dtype) for x in (reference, history, agents, agent_heading, agent_size, lanes)
    )
    ego_size = None if ego_size is None else ego_size.to(dtype)
    factor = _ratio("dt", cfg.dt, SIM_DT)
    _ratio("dt / history_dt", cfg.dt, cfg.history_dt)
    zero = plan.new_zeros(b, 1, 2)
    ego = _interp(torch.cat([zero, plan], 1), factor)  # (B, T, 2) at 0.1 s, T = F·factor + 1
    yaw = _headings(ego)
    # speed into each step; now, the logged speed (the last history step)
    now = (history[:, -1] - history[:, -2]).norm(dim=-1) / cfg.history_dt
    speed = torch.cat([now[:, None], (ego[:, 1:] - ego[:, :-1]).norm(dim=-1) / SIM_DT], 1)
    size = (ego.new_tensor(cfg.ego_size).expand(b, 2) if ego_size is None else ego_size)[:, None]
    ego_box = _corners(ego, yaw, size.expand(-1, ego.shape[1], -1))  # (B, T, 4, 2)

    # other agents at 0.1 s (masked steps stay masked)
    agents = torch.nan_to_num(agents)
    ax = _interp(agents.flatten(0, 1), factor).reshape(b, a, -1, 2)
    # headings unwrapped along time before they are interpolated (oncoming traffic sits at ±π)
    h = torch.nan_to_num(agent_heading)
    h = torch.cat([h[..., :1], h[..., :1] + torch.cumsum(wrap_angle(h.diff(dim=-1)), -1)], -1)
    ah = _interp(h.flatten(0, 1)[..., None], factor).reshape(b, a, -1)
    # a log step is observed as given; a step between two log steps when both are
    both = agent_mask[:, :, :-1] & agent_mask[:, :, 1:]
    am = torch.cat([both.repeat_interleave(factor, 2), agent_mask[:, :, -1:]], 2)
    am[:, :, ::factor] = agent_mask
    # an agent's speed over each log interval observed at both ends (backward difference; the
    # first interval's speed stands for now), zero where unknown
    log_speed = (agents[:, :, 1:] - agents[:, :, :-1]).norm(dim=-1) / cfg.dt
    log_speed = log_speed.masked_fill(~both, 0.0)
    a_speed = torch.cat([log_speed[:, :, :1], log_speed.repeat_interleave(factor, 2)], 2)
    agent_box = _corners(ax, ah, agent_size[:, :, None].expand(-1, -1, ax.shape[2], -1))
    t_steps = ego.shape[1]

    # lanes: drivable corridors and their directions
    d_corner, direction = _lane_geometry(ego_box, lanes, lane_mask)  # (B, T, 4, S)
    d_centre, _ = _lane_geometry(ego[:, :, None], lanes, lane_mask)
    drivable = (d_corner.min(-1).values <= cfg.drivable_margin).all(-1)  # (B, T)
    heading = torch.stack([yaw.cos(), yaw.sin()], -1)
    agrees = torch.einsum("btc,bsc->bts", heading, direction) > 0
    on_lane = ((d_centre[:, :, 0] <= cfg.drivable_margin) & agrees).any(-1)  # (B, T)

    dac = drivable.all(1).to(plan.dtype)
    step = torch.cat([ego.new_zeros(b, 1), (ego[:, 1:] - ego[:, :-1]).norm(dim=-1)], 1)
    against = _rolling_sum(step * (~on_lane), round(DDC_HORIZON_S / SIM_DT)).amax(1)
    ddc = torch.where(against < DDC_COMPLIANT_M, 1.0, torch.where(against < DDC_VIOLATION_M, 0.5, 0.0)).to(
        plan.dtype
    )

    # collisions (NC): classify each overlap as NAVSIM does
    rel = ax - ego[:, None]  # (B, A, T, 2)
    bearing = torch.atan2(rel[..., 1], rel[..., 0]) - yaw[:, None]
    bearing = torch.rad2deg(wrap_angle(bearing)).abs()
    overlap = boxes_overlap(ego_box[:, None].expand_as(agent_box), agent_box) & am
    front_edge = ego_box[..., :2, :]  # front-left, front-right
    front = _segment_hits_box(front_edge[:, None].expand(-1, a, -1, -1, -1), agent_box)
    ego_stopped = (speed <= EGO_STOPPED_SPEED)[:, None]
    stopped = a_speed <= STOPPED_SPEED
    rear = bearing > BEHIND_DEG
    lateral_fault = (~drivable | ~on_lane)[:, None]
    at_fault = ~ego_stopped & (stopped | (~rear & (front | lateral_fault)))
    ignored = torch.zeros(b, a, dtype=torch.bool, device=plan.device)
    fault = torch.zeros(b, dtype=torch.bool, device=plan.device)
    for t in range(t_steps):
        hit = overlap[:, :, t] & ~ignored
        fault |= (hit & at_fault[:, :, t]).any(-1)
        ignored |= hit & ~at_fault[:, :, t]
    nc = (~fault).to(plan.dtype)
    ignored_by_nc = ignored

    # TTC: the ego box pushed ahead at its speed, against the agents then
    ttc_fail = torch.zeros(b, dtype=torch.bool, device=plan.device)
    skip = ignored_by_nc.clone()  # a hit that is no infraction ignores the agent from then on
    last = t_steps - round(TTC_LOOKAHEAD_S[-1] / SIM_DT)
    for t in range(last):
        moving = (speed[:, t] >= STOPPED_SPEED)[:, None]
        infraction = (bearing[:, :, t] < AHEAD_DEG) | (
            lateral_fault[:, 0, t, None] & (bearing[:, :, t] <= BEHIND_DEG)
        )
        for look in TTC_LOOKAHEAD_S:
            k = t + round(look / SIM_DT)
            shifted = ego_box[:, t] + (heading[:, t] * speed[:, t, None] * look)[:, None]
            hit = boxes_overlap(shifted[:, None].expand(-1, a, -1, -1), agent_box[:, :, k]) & am[:, :, k]
            hit &= moving & ~skip
            ttc_fail |= (hit & infraction).any(-1)
            skip |= hit & ~infraction
    ttc = (~ttc_fail).to(plan.dtype)

    # EP along the logged future's path
    ref = torch.cat([zero, reference], 1)
    ref_progress = _progress_along(ref, ref[:, -1])
    plan_progress = _progress_along(ref, plan[:, -1]).clamp(min=0)
    multipliers = nc * dac * ddc
    norm = torch.maximum(ref_progress, plan_progress * multipliers)
    ep = torch.where(
        norm > PROGRESS_MIN_M, (plan_progress / norm.clamp(min=1e-6)).clamp(0, 1), torch.ones_like(norm)
    )

    lk_fail = _longest_run(d_centre[:, :, 0].amin(-1) > LANE_DEVIATION_M) >= round(LANE_KEEPING_S / SIM_DT)
    lk = (~lk_fail).to(plan.dtype)

    # comfort on the plan's own steps, after 1.5 s of history taken at the same rate
    every = max(1, round(cfg.dt / cfg.history_dt))
    past = history.flip(1)[:, ::every].flip(1)[:, -(round(HISTORY_COMFORT_S / cfg.dt) + 1) :]
    hc = comfort(torch.cat([past[:, :-1], zero, plan], 1), cfg.dt)

    tlc = torch.ones_like(nc) if lights is None else (~red_light_crossed(plan, *lights)).to(plan.dtype)
    weighted = (WEIGHTS["ep"] * ep + WEIGHTS["ttc"] * ttc + WEIGHTS["lk"] * lk + WEIGHTS["hc"] * hc) / sum(
        WEIGHTS.values()
    )
    return {
        "nc": nc,
        "dac": dac,
        "ddc": ddc,
        "tlc": tlc,
        "ep": ep,
        "ttc": ttc,
        "lk": lk,
        "hc": hc,
        "epdms": nc * dac * ddc * tlc * weighted,
    }


def _segment_hits_box(segment: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """Whether the segment ``(..., T, 2, 2)`` meets the box ``(..., T, 4, 2)`` (as a thin box)."""
    a, b = segment[..., 0, :], segment[..., 1, :]
    thin = torch.stack([a, b, b, a], -2)
    return boxes_overlap(thin, box)


def _progress_along(path: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """Arc length (m) of ``point`` ``(B, 2)`` projected onto the polyline ``path`` ``(B, T, 2)``."""
    a, b = path[:, :-1], path[:, 1:]
    ab = b - a
    seg = ab.norm(dim=-1)
    u = (((point[:, None] - a) * ab).sum(-1) / (seg**2).clamp(min=1e-9)).clamp(0, 1)
    d = (point[:, None] - (a + u[..., None] * ab)).norm(dim=-1)
    best = d.argmin(-1)
    before = F.pad(seg.cumsum(1), (1, 0))[:, :-1]
    rows = torch.arange(len(point), device=point.device)
    return before[rows, best] + u[rows, best] * seg[rows, best]
