"""Beta schedules for the forward process, computed in float64.

The forward process of DDPM adds noise with variance ``beta_t`` at step ``t = 1 … T``;
``alpha_bar_t = prod_{s <= t} (1 - beta_s)`` is the signal fraction left at step ``t``.
"""

from __future__ import annotations

import enum
import math

import torch


class BetaSchedule(str, enum.Enum):
    """The beta schedules of diffusers' ``DDPMScheduler``, by their usual names."""

    LINEAR = "linear"
    SCALED_LINEAR = "scaled_linear"
    COSINE = "squaredcos_cap_v2"
    SIGMOID = "sigmoid"


def make_betas(
    kind: BetaSchedule | str,
    num_train_timesteps: int,
    beta_start: float = 1e-4,
    beta_end: float = 2e-2,
    zero_terminal_snr: bool = False,
) -> torch.Tensor:
    """Betas ``beta_1 … beta_T`` of a schedule, in float64.

    * ``linear``: evenly spaced from ``beta_start`` to ``beta_end`` (Ho et al., 2020).
    * ``scaled_linear``: evenly spaced in sqrt(beta) (latent diffusion).
    * ``squaredcos_cap_v2``: ``alpha_bar(t) = cos²((t/T + s)/(1 + s) · π/2)``, ``s = 0.008``, betas
      capped at 0.999 (Nichol & Dhariwal, 2021); ``beta_start``/``beta_end`` are unused.
    * ``sigmoid``: ``beta_start + (beta_end - beta_start) · sigmoid(linspace(-6, 6, T))``.

    With ``zero_terminal_snr`` the schedule is rescaled so that ``alpha_bar_T = 0`` exactly (Lin et
    al., 2024, Algorithm 1); then ``beta_T = 1`` and every other beta stays in (0, 1).

    Args:
        kind: which schedule.
        num_train_timesteps: ``T >= 2``.
        beta_start: first beta of the linear-type schedules, in (0, 1).
        beta_end: last beta of the linear-type schedules, in [beta_start, 1).
        zero_terminal_snr: rescale to zero signal-to-noise ratio at ``t = T``.

    Shapes:
        Returns ``(T,)`` float64; entry ``i`` is ``beta_{i+1}``.

    Raises:
        ValueError: ``T < 2``, an unknown kind, or betas out of range.
    """
    kind = BetaSchedule(kind)
    if not isinstance(num_train_timesteps, int) or num_train_timesteps < 2:
        raise ValueError(f"num_train_timesteps must be an integer >= 2, got {num_train_timesteps!r}")
    if kind is not BetaSchedule.COSINE and not 0.0 < beta_start <= beta_end < 1.0:
        raise ValueError(
            f"need 0 < beta_start <= beta_end < 1, got beta_start={beta_start}, beta_end={beta_end}"
        )
    n = num_train_timesteps
    f64 = torch.float64
    if kind is BetaSchedule.LINEAR:
        betas = torch.linspace(beta_start, beta_end, n, dtype=f64)
    elif kind is BetaSchedule.SCALED_LINEAR:
        betas = torch.linspace(math.sqrt(beta_start), math.sqrt(beta_end), n, dtype=f64) ** 2
    elif kind is BetaSchedule.SIGMOID:
        betas = beta_start + (beta_end - beta_start) * torch.sigmoid(torch.linspace(-6, 6, n, dtype=f64))
    else:
        s = 0.008
        steps = torch.arange(n + 1, dtype=f64) / n
        alpha_bar = torch.cos((steps + s) / (1 + s) * math.pi / 2) ** 2
        betas = (1 - alpha_bar[1:] / alpha_bar[:-1]).clamp(min=1e-8, max=0.999)
    if zero_terminal_snr:
        betas = _rescale_zero_terminal_snr(betas)
    return betas


def _rescale_zero_terminal_snr(betas: torch.Tensor) -> torch.Tensor:
    """Shift and scale sqrt(alpha_bar) so that it ends at 0 and keeps its first value."""
    sqrt_ab = torch.cumprod(1 - betas, 0).sqrt()
    first, last = sqrt_ab[0].clone(), sqrt_ab[-1].clone()
    sqrt_ab = (sqrt_ab - last) * first / (first - last)
    alpha_bar = sqrt_ab**2
    alphas = torch.cat([alpha_bar[:1], alpha_bar[1:] / alpha_bar[:-1]])
    return 1 - alphas
