"""Truncation: the one object that says which diffusion steps training and inference use."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Truncation:
    """A truncated diffusion process over steps ``0 … t_trunc`` of a ``T``-step schedule.

    The online map is treated as a sample at ``t_trunc ≪ T`` (DiffSemanticFusion, eq. 6): training
    draws ``t`` uniformly from ``[1, t_trunc]`` and inference walks a strictly decreasing integer grid
    from ``t_trunc`` down to ``0``, the clean sample.

    Args:
        t_trunc: the truncation step, ``1 <= t_trunc <= T``.
        num_train_timesteps: ``T`` of the schedule it truncates.
    """

    t_trunc: int
    num_train_timesteps: int

    def __post_init__(self) -> None:
        if not isinstance(self.t_trunc, int) or not 1 <= self.t_trunc <= self.num_train_timesteps:
            raise ValueError(
                f"t_trunc must be an integer in [1, {self.num_train_timesteps}], got {self.t_trunc!r}"
            )

    def training_timesteps(
        self,
        batch_size: int,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """``(batch_size,)`` int64 steps drawn uniformly from ``[1, t_trunc]``."""
        t = torch.randint(1, self.t_trunc + 1, (batch_size,), generator=generator)
        return t.to(device) if device is not None else t

    def inference_timesteps(self, num_steps: int) -> torch.Tensor:
        """The grid ``t_trunc = g_0 > g_1 > … > g_k = 0`` for ``k = num_steps`` denoising steps.

        ``g_i = floor(t_trunc · (1 - i/k) + 1/2)``: evenly spaced, so with ``k <= t_trunc``
        consecutive values differ by at least one and the grid is strictly decreasing (no DDIM
        fixed-stride "previous timestep" drift).

        Shapes:
            Returns ``(num_steps + 1,)`` int64.

        Raises:
            ValueError: ``num_steps`` outside ``[1, t_trunc]``.
        """
        if not isinstance(num_steps, int) or not 1 <= num_steps <= self.t_trunc:
            raise ValueError(
                f"num_steps must be an integer in [1, t_trunc={self.t_trunc}], got {num_steps!r}"
            )
        i = torch.arange(num_steps + 1, dtype=torch.float64)
        return torch.floor(self.t_trunc * (1 - i / num_steps) + 0.5).long()
