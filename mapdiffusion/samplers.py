"""Samplers as pure functions over an explicit timestep grid.

Every sampler takes a ``denoise(x_scaled, t) -> x0_hat`` callable, the scaled state
``x̃ = x_t / sqrt(ᾱ_t)`` at ``timesteps[0]``, the grid itself and the schedule, and returns the final
sample together with the timesteps it visited. At each step the *current* sample goes to the
network (never the initial noise), and nothing is clipped: the codec has already put the data in a
normalised space, and clipping there would still bias a map that legitimately leaves the range.

Working on the scaled state (``x̃_t = x_0 + σ_t·ε``) makes a truncated start exact: the online map
*is* ``x̃_{t_trunc}`` in the deterministic start, and with an identity denoiser and η = 0 DDIM
returns it bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from mapdiffusion.schedules.noise_schedule import NoiseSchedule

DenoiseFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``(x_scaled (B, ...), t (B,) int64) -> x0_hat (B, ...)``."""


@dataclass(frozen=True)
class SamplerOutput:
    """A finished sample and the grid that produced it.

    Attributes:
        sample: ``(B, ...)`` the clean sample (scaled state at ``t = 0`` equals ``x_0``).
        timesteps: ``(k + 1,)`` int64, the steps visited, first to last.
        trajectory: the scaled state at each visited step, ``trajectory[i]`` at ``timesteps[i]``
            (so ``trajectory[-1] is sample``).
    """

    sample: torch.Tensor
    timesteps: torch.Tensor
    trajectory: tuple[torch.Tensor, ...]


def _check_grid(x: torch.Tensor, timesteps: torch.Tensor, schedule: NoiseSchedule) -> list[int]:
    if timesteps.dim() != 1 or timesteps.numel() < 2:
        raise ValueError(
            f"timesteps must be a 1-D grid of at least 2 steps, got shape {tuple(timesteps.shape)}"
        )
    grid = [int(t) for t in timesteps]
    if any(a <= b for a, b in zip(grid[:-1], grid[1:])):
        raise ValueError(f"timesteps must be strictly decreasing, got {grid}")
    if grid[-1] != 0:
        raise ValueError(f"timesteps must end at 0 (the clean sample), got {grid[-1]}")
    if float(schedule.alphas_cumprod[grid[0]]) <= 0.0:
        raise ValueError(f"cannot start at t={grid[0]}: ᾱ_t = 0 there (zero terminal SNR); truncate earlier")
    return grid


def _step_tensor(x: torch.Tensor, t: int) -> torch.Tensor:
    return torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)


def ddim(
    denoise: DenoiseFn,
    x: torch.Tensor,
    timesteps: torch.Tensor,
    schedule: NoiseSchedule,
    eta: float = 0.0,
    generator: torch.Generator | None = None,
) -> SamplerOutput:
    """DDIM (Song et al., 2021) on any strictly decreasing grid ending at 0.

    Step ``t → s``: ``ε̂ = (x̃_t - x̂_0)/σ_t`` and
    ``x_s = sqrt(ᾱ_s)·x̂_0 + sqrt(1 - ᾱ_s - c²)·ε̂ + c·z`` with
    ``c = η·sqrt((1 - ᾱ_s)/(1 - ᾱ_t)·(1 - ᾱ_t/ᾱ_s))``, ``z ~ N(0, I)``; the last step returns ``x̂_0``.

    Args:
        denoise: predicts ``x̂_0`` from the scaled state and the step.
        x: ``(B, ...)`` scaled state at ``timesteps[0]``.
        timesteps: ``(k + 1,)`` strictly decreasing, ending at 0.
        schedule: the noise schedule the grid indexes.
        eta: 0 for deterministic DDIM, 1 for DDPM-like stochasticity.
        generator: random source for ``z`` when ``eta > 0``.
    """
    grid = _check_grid(x, timesteps, schedule)
    ab = schedule.alphas_cumprod
    states = [x]
    for t, s in zip(grid[:-1], grid[1:]):
        x0 = denoise(x, _step_tensor(x, t))
        if s == 0:
            states.append(x0)
            break
        ab_t, ab_s = ab[t], ab[s]
        eps = (x - x0) / ((1 - ab_t) / ab_t).sqrt().to(x.dtype)
        c = eta * ((1 - ab_s) / (1 - ab_t) * (1 - ab_t / ab_s)).clamp(min=0).sqrt()
        direction = (1 - ab_s - c**2).clamp(min=0).sqrt()
        x = x0 + (direction / ab_s.sqrt()).to(x.dtype) * eps
        if eta > 0:
            z = torch.randn(x.shape, generator=generator, dtype=x.dtype).to(x.device)
            x = x + (c / ab_s.sqrt()).to(x.dtype) * z
        states.append(x)
    return SamplerOutput(sample=states[-1], timesteps=timesteps.clone(), trajectory=tuple(states))


def ddpm(
    denoise: DenoiseFn,
    x: torch.Tensor,
    timesteps: torch.Tensor,
    schedule: NoiseSchedule,
    generator: torch.Generator | None = None,
) -> SamplerOutput:
    """Ancestral sampling from the posterior ``q(x_s | x_t, x̂_0)`` (Ho et al., 2020), any grid.

    With ``ᾱ_{t|s} = ᾱ_t/ᾱ_s`` the posterior has mean
    ``sqrt(ᾱ_s)·(1-ᾱ_{t|s})/(1-ᾱ_t)·x̂_0 + sqrt(ᾱ_{t|s})·(1-ᾱ_s)/(1-ᾱ_t)·x_t`` and variance
    ``(1-ᾱ_s)/(1-ᾱ_t)·(1-ᾱ_{t|s})``; on the scaled state the mean is a convex combination of
    ``x̂_0`` and ``x̃_t``. The last step (``s = 0``, zero variance) returns ``x̂_0``.

    Args:
        denoise: predicts ``x̂_0`` from the scaled state and the step.
        x: ``(B, ...)`` scaled state at ``timesteps[0]``.
        timesteps: ``(k + 1,)`` strictly decreasing, ending at 0.
        schedule: the noise schedule the grid indexes.
        generator: random source of the posterior noise.
    """
    grid = _check_grid(x, timesteps, schedule)
    ab = schedule.alphas_cumprod
    states = [x]
    for t, s in zip(grid[:-1], grid[1:]):
        x0 = denoise(x, _step_tensor(x, t))
        if s == 0:
            states.append(x0)
            break
        ab_t, ab_s = ab[t], ab[s]
        beta_ts = 1 - ab_t / ab_s
        w_x0 = (beta_ts / (1 - ab_t)).to(x.dtype)
        w_xt = ((ab_t / ab_s) * (1 - ab_s) / (1 - ab_t)).to(x.dtype)
        std = ((1 - ab_s) / (1 - ab_t) * beta_ts).sqrt() / ab_s.sqrt()
        z = torch.randn(x.shape, generator=generator, dtype=x.dtype).to(x.device)
        x = w_x0 * x0 + w_xt * x + std.to(x.dtype) * z
        states.append(x)
    return SamplerOutput(sample=states[-1], timesteps=timesteps.clone(), trajectory=tuple(states))
