"""Multimodal trajectory-prediction metrics: minADE_K, minFDE_K, MR_K, minAHE_K, minFHE_K.

For ``K`` predicted modes of a scene's agent and its ground-truth future (valid steps only):

* ADE_k: mean displacement (m) of mode k over the valid future steps; FDE_k: displacement at the
  last valid step. minADE = min_k ADE_k, minFDE = min_k FDE_k (each minimised on its own, as
  nuScenes and QCNet report them);
* MR: 1 when minFDE exceeds ``miss_threshold`` (2 m), the share of such scenes;
* AHE_k: mean absolute heading error (deg) of mode k over the valid steps, FHE_k the one at the
  last valid step; minAHE = min_k AHE_k, minFHE = min_k FHE_k. A mode's heading at a step is the
  direction of its displacement into that step (from "now" for the first), carried over from
  the step before while it moves less than ``min_motion`` (a standing mode keeps the heading it
  had, starting from the agent's heading now, 0 in the agent's frame).

Scenes without a valid future step are left out of every mean.
"""

from __future__ import annotations

import math

import torch

METRICS = ("minADE", "minFDE", "MR", "minAHE", "minFHE")


def trajectory_headings(
    trajectories: torch.Tensor, start_heading: torch.Tensor | float = 0.0, min_motion: float = 0.05
) -> torch.Tensor:
    """Headings (rad) of trajectories from their displacements (see the module docstring).

    Args:
        trajectories: positions (m), relative to a start at the origin of their frame.
        start_heading: heading (rad) at the start, per trajectory or one for all.
        min_motion: a step moving less than this (m) keeps the previous heading.

    Shapes:
        trajectories: ``(..., T, 2)``; returns ``(..., T)``.
    """
    start = torch.zeros_like(trajectories[..., :1, :])
    step = torch.diff(torch.cat([start, trajectories], dim=-2), dim=-2)
    moving = step.norm(dim=-1) >= min_motion
    angle = torch.atan2(step[..., 1], step[..., 0])
    init = torch.as_tensor(start_heading, dtype=trajectories.dtype, device=trajectories.device)
    init = init.expand(trajectories.shape[:-2])[..., None]
    angle = torch.cat([init, angle], dim=-1)
    moving = torch.cat([torch.ones_like(moving[..., :1]), moving], dim=-1)
    # index of the last moving step at or before each step, carried forward
    idx = torch.arange(angle.shape[-1], device=angle.device).expand_as(angle)
    last = torch.where(moving, idx, torch.zeros_like(idx)).cummax(dim=-1).values
    return angle.gather(-1, last)[..., 1:]


def prediction_metrics(
    trajectories: torch.Tensor,
    future: torch.Tensor,
    future_mask: torch.Tensor,
    future_heading: torch.Tensor,
    miss_threshold: float = 2.0,
) -> dict[str, float]:
    """The metrics of the module docstring, averaged over scenes.

    Args:
        trajectories: ``K`` predicted modes (m), in the agent's frame (agent at the origin now,
            heading 0).
        future: ground-truth future positions (m), same frame.
        future_mask: True where the future is observed.
        future_heading: ground-truth future yaws (rad), same frame.
        miss_threshold: final displacement (m) above which a scene is a miss.

    Shapes:
        trajectories: ``(B, K, T, 2)``; future: ``(B, T, 2)``; future_mask, future_heading: ``(B, T)``.

    Returns:
        ``{"minADE", "minFDE" (m), "MR" (share), "minAHE", "minFHE" (deg), "count" (scenes)}``;
        NaN means when no scene has a valid step.

    Raises:
        ValueError: shapes that do not match.
    """
    if trajectories.dim() != 4 or trajectories.shape[-1] != 2:
        raise ValueError(f"trajectories must have shape (B, K, T, 2), got {tuple(trajectories.shape)}")
    b, _, t, _ = trajectories.shape
    for name, value, shape in (
        ("future", future, (b, t, 2)),
        ("future_mask", future_mask, (b, t)),
        ("future_heading", future_heading, (b, t)),
    ):
        if tuple(value.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")
    if future_mask.dtype != torch.bool:
        raise TypeError(f"future_mask must be bool, got {future_mask.dtype}")
    ok = future_mask.any(-1)
    traj, mask = trajectories[ok].double(), future_mask[ok]
    fut, head = future[ok].double().nan_to_num(), future_heading[ok].double().nan_to_num()
    if len(traj) == 0:
        return {m: math.nan for m in METRICS} | {"count": 0}
    valid = mask[:, None].double()
    steps = valid.sum(-1)
    last = (mask * torch.arange(t, device=mask.device)).argmax(-1)[:, None, None].expand(-1, traj.shape[1], 1)

    dist = (traj - fut[:, None]).norm(dim=-1)
    ade = (dist * valid).sum(-1) / steps
    fde = dist.gather(-1, last)[..., 0]
    err = (trajectory_headings(traj) - head[:, None] + math.pi).remainder(2 * math.pi) - math.pi
    err = err.abs().rad2deg()
    ahe = (err * valid).sum(-1) / steps
    fhe = err.gather(-1, last)[..., 0]
    min_fde = fde.min(-1).values
    return {
        "minADE": float(ade.min(-1).values.mean()),
        "minFDE": float(min_fde.mean()),
        "MR": float((min_fde > miss_threshold).double().mean()),
        "minAHE": float(ahe.min(-1).values.mean()),
        "minFHE": float(fhe.min(-1).values.mean()),
        "count": int(len(traj)),
    }
