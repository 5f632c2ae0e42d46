"""The forward process ``q(x_t | x_0)`` as a module whose tables are float64 buffers."""

from __future__ import annotations

import torch
from torch import nn

from mapdiffusion.schedules.betas import BetaSchedule, make_betas


class NoiseSchedule(nn.Module):
    """Variance-preserving forward process ``x_t = sqrt(ᾱ_t)·x_0 + sqrt(1 - ᾱ_t)·ε``.

    Timesteps run over ``t = 0 … T``: ``t = 0`` is the clean sample (``ᾱ_0 = 1``) and
    ``ᾱ_t = prod_{s=1..t} (1 - β_s)``. Tables are float64 buffers (saved with the module); lookups
    return the dtype of the tensor they are applied to.

    Besides the usual ``x_t``, samplers here work on the *scaled* state
    ``x̃_t = x_t / sqrt(ᾱ_t) = x_0 + σ_t·ε`` with ``σ_t = sqrt((1 - ᾱ_t) / ᾱ_t)``, the
    variance-exploding form of the same process. It lets a truncated sampler start exactly at a
    given map (``x̃_{t_trunc} = map``) and makes an identity denoiser return its input bit for bit.

    Args:
        kind: beta schedule (see :func:`~mapdiffusion.schedules.betas.make_betas`).
        num_train_timesteps: ``T``.
        beta_start: first beta of linear-type schedules.
        beta_end: last beta of linear-type schedules.
        zero_terminal_snr: rescale so that ``ᾱ_T = 0``.
    """

    betas: torch.Tensor
    alphas_cumprod: torch.Tensor

    def __init__(
        self,
        kind: BetaSchedule | str = BetaSchedule.LINEAR,
        num_train_timesteps: int = 1000,
        beta_start: float = 1e-4,
        beta_end: float = 2e-2,
        zero_terminal_snr: bool = False,
    ) -> None:
        super().__init__()
        self.kind = BetaSchedule(kind)
        self.num_train_timesteps = num_train_timesteps
        betas = make_betas(kind, num_train_timesteps, beta_start, beta_end, zero_terminal_snr)
        one = torch.ones(1, dtype=torch.float64)
        alpha_bar = torch.cumprod(1 - betas, 0)
        if zero_terminal_snr:
            alpha_bar[-1] = 0.0  # exact, not a rounding residue
        self.register_buffer("betas", torch.cat([torch.zeros(1, dtype=torch.float64), betas]))
        self.register_buffer("alphas_cumprod", torch.cat([one, alpha_bar]))

    def _check_t(self, t: torch.Tensor) -> torch.Tensor:
        if not isinstance(t, torch.Tensor) or t.dtype not in (torch.int32, torch.int64):
            raise TypeError(f"t must be an integer tensor, got {type(t).__name__} {getattr(t, 'dtype', '')}")
        if t.numel() and (int(t.min()) < 0 or int(t.max()) > self.num_train_timesteps):
            raise ValueError(
                f"t must lie in [0, {self.num_train_timesteps}], got [{int(t.min())}, {int(t.max())}]"
            )
        return t.long()

    def alpha_bar(self, t: torch.Tensor, like: torch.Tensor | None = None) -> torch.Tensor:
        """``ᾱ_t`` for integer steps ``t``, shaped to broadcast against ``like`` (batch first)."""
        out = self.alphas_cumprod[self._check_t(t).to(self.alphas_cumprod.device)]
        if like is None:
            return out
        out = out.to(device=like.device, dtype=like.dtype)
        return out.reshape(out.shape + (1,) * (like.dim() - out.dim()))

    def sigma(self, t: torch.Tensor, like: torch.Tensor | None = None) -> torch.Tensor:
        """``σ_t = sqrt((1 - ᾱ_t) / ᾱ_t)`` of the scaled state; computed in float64 (inf at ᾱ_t = 0)."""
        ab = self.alphas_cumprod[self._check_t(t).to(self.alphas_cumprod.device)]
        out = ((1 - ab) / ab).sqrt()
        if like is None:
            return out
        out = out.to(device=like.device, dtype=like.dtype)
        return out.reshape(out.shape + (1,) * (like.dim() - out.dim()))

    def timestep_for_noise(self, sigma: float) -> int:
        """The smallest step ``t >= 1`` whose scaled-state noise ``σ_t`` reaches ``sigma``.

        This is how to choose ``t_trunc``: measure the online map's error in latent units (the
        RMS per-coordinate error divided by the codec scale) and truncate where the diffusion noise
        matches it. Returns ``T`` when even ``σ_T`` is smaller (or the last step with finite σ).
        """
        if not sigma >= 0:
            raise ValueError(f"sigma must be a non-negative number, got {sigma!r}")
        ab = self.alphas_cumprod[1:]
        sig = ((1 - ab) / ab.clamp(min=1e-300)).sqrt()
        hits = (sig >= sigma).nonzero()
        return int(hits[0]) + 1 if len(hits) else self.num_train_timesteps

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Draw from ``q(x_t | x_0)``: ``sqrt(ᾱ_t)·x_0 + sqrt(1 - ᾱ_t)·noise``.

        Shapes:
            x0, noise: ``(B, ...)``; t: ``(B,)``; returns ``(B, ...)``.
        """
        ab = self.alpha_bar(t, like=x0)
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    def extra_repr(self) -> str:
        return f"kind={self.kind.value}, T={self.num_train_timesteps}"
