"""``MapDiffusion``: codec + truncated schedule + denoiser, with the training loss and the samplers."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from mapdiffusion import samplers
from mapdiffusion._validation import check_context, check_finite, check_same, check_tensor, resolve_masks
from mapdiffusion.config import MapDiffusionConfig
from mapdiffusion.denoisers import build_denoiser
from mapdiffusion.schedules import NoiseSchedule, Prediction, Truncation, from_x0


@dataclass(frozen=True)
class RefineOutput:
    """Attributes:
    refined: ``(B, N, P, D_in)`` the refined map in physical units; invalid points are returned
        exactly as given.
    timesteps: ``(k + 1,)`` the steps visited, ``t_trunc`` first and ``0`` last.
    """

    refined: torch.Tensor
    timesteps: torch.Tensor


@dataclass(frozen=True)
class SampleOutput:
    """Attributes:
    samples: ``(K, B, N, P, D_in)`` hypotheses.
    mean: ``(B, N, P, D_in)`` their mean (angles: the decoded mean latent).
    spread: ``(B, N, P)`` per-point spread, ``sqrt(mean_k ‖x_k - mean‖²)`` over the codec's linear
        channels, in their unit (m for Cartesian maps).
    timesteps: ``(k + 1,)`` the steps visited.
    """

    samples: torch.Tensor
    mean: torch.Tensor
    spread: torch.Tensor
    timesteps: torch.Tensor


class MapDiffusion(nn.Module):
    """Truncated map diffusion (DiffSemanticFusion, eqs. 6–7), correct by construction.

    The online map ``v`` is the start of a *truncated* forward process:
    ``τ_t = sqrt(ᾱ_t)·v + sqrt(1 - ᾱ_t)·ε`` with ``t ∈ [1, t_trunc]``; the denoiser, which sees
    ``τ_t``, the step and the scene condition but never the target, predicts the clean map.

    * :meth:`loss` noises the online map and regresses the ground-truth map;
    * :meth:`refine` starts at ``t_trunc`` from the online map itself (deterministic) or the online
      map noised to ``t_trunc``, and walks a strictly decreasing grid to ``t = 0``, feeding the
      *current* sample to the network at every step;
    * :meth:`sample` draws K hypotheses and their per-point spread.

    Nothing is clipped, so metres and radians keep their values. Gradients flow through every
    method: wrap inference in ``torch.no_grad()``; leave it out to train a host predictor jointly.

    Shapes:
        online, target ``(B, N, P, D_in)``; element_mask ``(B, N)``; point_mask ``(B, N, P)``;
        cond ``(B, M, C)``; cond_mask ``(B, M)``; element_class ``(B, N)`` int.
    """

    def __init__(self, config: MapDiffusionConfig | None = None) -> None:
        super().__init__()
        self.config = config or MapDiffusionConfig()
        cfg = self.config
        self.codec = cfg.codec
        self.schedule = NoiseSchedule(**vars(cfg.schedule))
        self.truncation = Truncation(cfg.t_trunc, cfg.schedule.num_train_timesteps)
        self.prediction = Prediction(cfg.prediction)
        self.denoiser = build_denoiser(cfg.denoiser)

    # ------------------------------------------------------------------ inputs
    def _prepare(self, name, x, element_mask, point_mask):
        d = self.codec.input_dim
        check_tensor(name, x, 4, f"(B, N, P, D={d})")
        if x.shape[-1] != d:
            raise ValueError(
                f"{name} must have shape (B, N, P, D={d}) for the {self.codec.name} codec, got {tuple(x.shape)}"
            )
        if x.shape[2] < self.config.min_points:
            raise ValueError(
                f"{name} must have P >= {self.config.min_points} points per element, got P={x.shape[2]}"
                + (
                    " (a single point has no direction; set min_points=1 for set-valued inputs)"
                    if x.shape[2] == 1
                    else ""
                )
            )
        element_mask, point_mask = resolve_masks(x, element_mask, point_mask)
        check_finite(name, x, point_mask)
        weight = next(self.denoiser.parameters())
        if x.dtype != weight.dtype or x.device != weight.device:
            raise TypeError(
                f"{name} is {x.dtype} on {x.device} but the model is {weight.dtype} on {weight.device}; "
                "convert one to match"
            )
        filled = x.masked_fill(~point_mask[..., None], 0.0)
        return filled, element_mask, point_mask

    def _context(self, context_polylines, context_mask, batch: int):
        """Context polylines in the latent (encoded like the map), or ``(None, None)``."""
        what = f" for the {self.codec.name} codec"
        context, mask = check_context(context_polylines, context_mask, batch, self.codec.input_dim, what)
        return (None, None) if context is None else (self.codec.encode(context), mask)

    def noise_scale(self, t: int | None = None) -> float:
        """``σ_t = sqrt((1 - ᾱ_t)/ᾱ_t)`` in latent units at ``t`` (default ``t_trunc``).

        Multiply by the codec's scale to read it in physical units: the Cartesian default maps
        ±30 m to ±1, so ``σ = 0.02`` is 0.6 m along x and 0.3 m along y.
        """
        t = self.truncation.t_trunc if t is None else t
        return float(self.schedule.sigma(torch.tensor([t]))[0])

    def _x0_hat(
        self,
        x_scaled,
        t,
        element_mask,
        point_mask,
        cond,
        cond_mask,
        element_class,
        context=None,
        context_mask=None,
    ):
        """Predicted clean latent from the scaled state: ``x̂_0 = x̃_t + c·raw`` (exact identity at raw = 0)."""
        ab = self.schedule.alpha_bar(t, like=x_scaled)
        x_t = ab.sqrt() * x_scaled
        raw = self.denoiser(
            x_t, t, element_mask, point_mask, cond, cond_mask, element_class, context, context_mask
        )
        if self.prediction is Prediction.X0:
            return x_scaled + raw
        if self.prediction is Prediction.EPSILON:
            return x_scaled - self.schedule.sigma(t, like=x_scaled) * raw
        return x_scaled - (1 - ab).sqrt() * raw

    # ------------------------------------------------------------------ training
    def loss(
        self,
        online: torch.Tensor,
        target: torch.Tensor | None = None,
        element_mask: torch.Tensor | None = None,
        point_mask: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
        element_class: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: bool = True,
        deterministic_fraction: float = 0.0,
        context_polylines: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Diffusion loss of eq. 7: noise the *online* map at ``t ~ U[1, t_trunc]``, regress ``target``.

        The error is taken in the space of the configured prediction (x0, ε or v, all derived from
        ``target``), squared, summed over the latent channels and masked; see
        :class:`~mapdiffusion.MapDiffusionConfig` for the reduction. Without ``target`` the model
        learns to denoise toward the online map itself. The denoiser never receives ``target``.

        With ``noise=False`` the same network is trained as a plain one-shot regressor: it sees the
        online map itself at ``t = t_trunc`` — exactly what a deterministic one-step :meth:`refine`
        gives it — the ablation that tells what the diffusion training adds.

        ``deterministic_fraction`` of the scenes (each drawn independently) are instead given that
        deterministic start, the online map un-noised at ``t_trunc``, so that the state
        ``refine(start="deterministic")`` begins from is one the network was trained on; the rest are
        noised as in eq. 7. ``0`` is the paper's objective, ``1`` the same as ``noise=False``.

        ``context_polylines`` (physical units, like ``online``; for instance the tracks of the agents
        observed in the scene) are read, never noised or refined, by a denoiser built with
        ``DenoiserConfig(context_polylines=True)``.

        Returns:
            A scalar tensor (0 with a gradient path when no point is valid).

        Raises:
            ValueError: ``deterministic_fraction`` outside ``[0, 1]`` (and the input checks).
        """
        if not 0.0 <= float(deterministic_fraction) <= 1.0:
            raise ValueError(f"deterministic_fraction must lie in [0, 1], got {deterministic_fraction!r}")
        x, element_mask, point_mask = self._prepare("online", online, element_mask, point_mask)
        z_online = self.codec.encode(x)
        if target is None:
            z_target = z_online
        else:
            check_tensor("target", target, 4, f"(B, N, P, D={self.codec.input_dim}) like online")
            if target.shape != online.shape:
                raise ValueError(
                    f"target must have the shape of online {tuple(online.shape)}, got {tuple(target.shape)}"
                )
            check_same("target", target, "online", online)
            check_finite("target", target, point_mask)
            z_target = self.codec.encode(target.masked_fill(~point_mask[..., None], 0.0))
        b = x.shape[0]
        if noise:
            t = self.truncation.training_timesteps(b, generator=generator, device=x.device)
            eps = torch.randn(z_online.shape, generator=generator, dtype=x.dtype).to(x.device)
            if deterministic_fraction > 0:
                u = torch.rand(b, generator=generator, dtype=torch.float64).to(x.device)
                start = u < deterministic_fraction
                t = torch.where(start, torch.full_like(t, self.truncation.t_trunc), t)
                eps = eps * (~start).to(eps.dtype).view(b, *([1] * (eps.dim() - 1)))
            x_scaled = z_online + self.schedule.sigma(t, like=z_online) * eps
        else:
            t = torch.full((b,), self.truncation.t_trunc, dtype=torch.long, device=x.device)
            x_scaled = z_online
        ctx = self._context(context_polylines, context_mask, b)
        x0_hat = self._x0_hat(x_scaled, t, element_mask, point_mask, cond, cond_mask, element_class, *ctx)
        ab = self.schedule.alpha_bar(t, like=z_online)
        x_t = ab.sqrt() * x_scaled
        pred = from_x0(x0_hat, x_t, ab, self.prediction)
        goal = from_x0(z_target, x_t, ab, self.prediction)
        err = ((pred - goal) ** 2).sum(-1) * point_mask.to(x.dtype)
        if self.config.loss_reduction == "sum":
            return err.sum() / max(b, 1)
        return err.sum() / point_mask.sum().clamp(min=1)

    # ------------------------------------------------------------------ inference
    def _sample_latent(self, x_start, num_steps, sampler, eta, generator, masks):
        grid = self.truncation.inference_timesteps(num_steps)
        denoise = lambda xs, t: self._x0_hat(xs, t, *masks)  # noqa: E731
        if sampler == "ddim":
            return samplers.ddim(denoise, x_start, grid, self.schedule, eta=eta, generator=generator)
        if sampler == "ddpm":
            return samplers.ddpm(denoise, x_start, grid, self.schedule, generator=generator)
        raise ValueError(f"sampler must be 'ddim' or 'ddpm', got {sampler!r}")

    def refine(
        self,
        online: torch.Tensor,
        element_mask: torch.Tensor | None = None,
        point_mask: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
        element_class: torch.Tensor | None = None,
        num_steps: int = 1,
        start: str = "deterministic",
        sampler: str = "ddim",
        eta: float = 0.0,
        generator: torch.Generator | None = None,
        context_polylines: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
    ) -> RefineOutput:
        """Refine an online map by truncated reverse diffusion from ``t_trunc`` to 0.

        Args:
            online: the online map, physical units.
            num_steps: denoising steps ``k ∈ [1, t_trunc]``.
            start: ``"deterministic"`` takes the online map itself as the scaled sample at
                ``t_trunc``; ``"noised"`` adds the noise of ``t_trunc`` to it first.
            sampler: ``"ddim"`` (``eta`` sets its stochasticity) or ``"ddpm"``.
            generator: random source for the noised start and stochastic samplers.
            context_polylines: ``(B, M, S, D_in)`` polylines the denoiser reads but never moves
                (see :meth:`loss`), with their ``(B, M, S)`` ``context_mask``.
        """
        x, element_mask, point_mask = self._prepare("online", online, element_mask, point_mask)
        if start not in ("deterministic", "noised"):
            raise ValueError(f"start must be 'deterministic' or 'noised', got {start!r}")
        z = self.codec.encode(x)
        if x.shape[1] == 0:
            return RefineOutput(online.clone(), self.truncation.inference_timesteps(num_steps))
        x_start = z
        if start == "noised":
            eps = torch.randn(z.shape, generator=generator, dtype=z.dtype).to(z.device)
            x_start = z + self.noise_scale() * eps
        ctx = self._context(context_polylines, context_mask, x.shape[0])
        masks = (element_mask, point_mask, cond, cond_mask, element_class, *ctx)
        out = self._sample_latent(x_start, num_steps, sampler, eta, generator, masks)
        refined = self.codec.apply_refinement(x, z, out.sample)
        refined = torch.where(point_mask[..., None], refined, online)
        return RefineOutput(refined, out.timesteps)

    def sample(
        self,
        online: torch.Tensor,
        element_mask: torch.Tensor | None = None,
        point_mask: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
        element_class: torch.Tensor | None = None,
        num_samples: int = 8,
        num_steps: int = 1,
        sampler: str = "ddim",
        eta: float = 0.0,
        generator: torch.Generator | None = None,
        context_polylines: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
    ) -> SampleOutput:
        """K hypotheses from K independent noised starts, and their per-point spread."""
        if not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be an integer >= 1, got {num_samples!r}")
        x, element_mask, point_mask = self._prepare("online", online, element_mask, point_mask)
        k, b = num_samples, x.shape[0]
        rep = lambda a: None if a is None else a.repeat(k, *([1] * (a.dim() - 1)))  # noqa: E731
        xk = rep(x)
        z = self.codec.encode(xk)
        eps = torch.randn(z.shape, generator=generator, dtype=z.dtype).to(z.device)
        ctx = self._context(context_polylines, context_mask, b)
        masks = tuple(rep(a) for a in (element_mask, point_mask, cond, cond_mask, element_class, *ctx))
        if x.shape[1] == 0:
            grid = self.truncation.inference_timesteps(num_steps)
            empty = online.new_zeros(online.shape[:3])
            return SampleOutput(online[None].repeat(k, 1, 1, 1, 1), online.clone(), empty, grid)
        out = self._sample_latent(z + self.noise_scale() * eps, num_steps, sampler, eta, generator, masks)
        samples = self.codec.apply_refinement(xk, z, out.sample).reshape(k, b, *x.shape[1:])
        z_mean = out.sample.reshape(k, b, *z.shape[1:]).mean(0)
        mean = self.codec.apply_refinement(x, self.codec.encode(x), z_mean)
        lin = list(self.codec.linear_dims)
        spread = ((samples - mean[None])[..., lin] ** 2).sum(-1).mean(0).sqrt()
        valid = point_mask[..., None]
        samples = torch.where(valid[None], samples, online[None])
        mean = torch.where(valid, mean, online)
        spread = spread.masked_fill(~point_mask, 0.0)
        return SampleOutput(samples, mean, spread, out.timesteps)

    def forward(self, online: torch.Tensor, *args, **kwargs) -> RefineOutput:
        """Same as :meth:`refine`."""
        return self.refine(online, *args, **kwargs)

    # ------------------------------------------------------------------ checkpoints
    def save(self, path) -> None:
        """Write weights, config and versions to one safetensors file (see :mod:`mapdiffusion.checkpoint`)."""
        from mapdiffusion.checkpoint import save_checkpoint

        save_checkpoint(self, path)

    @classmethod
    def load(cls, path, map_location: str | torch.device = "cpu") -> MapDiffusion:
        """Rebuild a model written by :meth:`save`."""
        from mapdiffusion.checkpoint import load_checkpoint

        return load_checkpoint(path, map_location=map_location)
