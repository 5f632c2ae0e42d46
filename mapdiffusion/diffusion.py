"""``MapDiffusion``: codec + truncated schedule + denoiser, with the training loss and the samplers."""

from __future__ import annotations

import math

import torch
from torch import nn

from mapdiffusion import samplers, sparse, trust_steps
from mapdiffusion._validation import (
    check_context,
    check_finite,
    check_mask,
    check_same,
    check_tensor,
    resolve_masks,
)
from mapdiffusion.config import MapDiffusionConfig
from mapdiffusion.denoisers import build_denoiser
from mapdiffusion.denoisers.trust import (
    ONLINE,
    REFINED,
    SMOOTHED_REFINED,
    TrustHead,
)
from mapdiffusion.end_stage import build_end_stage
from mapdiffusion.outputs import LossDraws, RefineOutput, SampleOutput
from mapdiffusion.scene_gate import build_scene_gate
from mapdiffusion.schedules import NoiseSchedule, Prediction, Truncation, from_x0
from mapdiffusion.spread_calibration import SpreadCalibrator

SMOOTHING_GAIN = 16.0
"""The smoothing step's gate is ``SMOOTHING_GAIN·w`` for its parameter ``w``: an optimiser's step on
``w`` (about the learning rate, for Adam) moves the gate 16 times as far, so the one number opens
within the few hundred steps of a benchmark run as well as over a host's long training."""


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
        self.trust = None
        if cfg.trust is not None:
            sigma = self.noise_scale()
            physical = math.sqrt(sum(s * s for s in self.codec.scale)) if self.codec.linear_dims else 1.0
            num_classes = cfg.denoiser.num_classes
            self.trust = TrustHead(
                cfg.trust,
                self.codec.latent_dim,
                num_classes,
                sigma,
                sigma * physical,
                len(self.codec.linear_dims),
            )
        self.scene_gate = build_scene_gate(cfg.trust, self.codec.name)
        self.end_stage = build_end_stage(cfg.trust, self.codec.name)
        self.spread_calibrator = SpreadCalibrator() if cfg.trust and cfg.trust.spread_calibrator else None

        # MapDiffusionConfig.smoothing's learned step, gate SMOOTHING_GAIN·w; w = 0: the identity
        self.smoothing_weight = nn.Parameter(torch.zeros(())) if cfg.smoothing > 0 else None

    # ------------------------------------------------------------------ inputs
    def _prepare(self, name, x, element_mask, point_mask):
        d = self.codec.input_dim
        check_tensor(name, x, 4, f"(B, N, P, D={d})")
        if x.shape[-1] != d:
            raise ValueError(
                f"{name} must have shape (B, N, P, D={d}) for the {self.codec.name} codec, got {tuple(x.shape)}"
            )
        self._check_fits(name, x, x.shape[2])
        element_mask, point_mask = resolve_masks(x, element_mask, point_mask)
        check_finite(name, x, point_mask)
        filled = x.masked_fill(~point_mask[..., None], 0.0)
        return filled, element_mask, point_mask

    def _check_fits(self, name: str, x: torch.Tensor, p: int) -> None:
        """``P >= min_points``, and ``x`` of the model's dtype and device."""
        if p < self.config.min_points:
            raise ValueError(
                f"{name} must have P >= {self.config.min_points} points per element, got P={p}"
                + (
                    " (a single point has no direction; set min_points=1 for set-valued inputs)"
                    if p == 1
                    else ""
                )
            )
        weight = next(self.denoiser.parameters())
        if x.dtype != weight.dtype or x.device != weight.device:
            raise TypeError(
                f"{name} is {x.dtype} on {x.device} but the model is {weight.dtype} on {weight.device}; "
                "convert one to match"
            )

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
        return self._x0_from(x_scaled, raw, t, ab)

    def smoothing_step_valid(self, values: torch.Tensor, slot: torch.Tensor, shape: tuple) -> torch.Tensor:
        """``z + g·(S_λ(z) - z)`` (``MapDiffusionConfig.smoothing``) on the valid points of a
        ``(B, N, P)`` map: ``values`` ``(V, D)`` at the flat ``slot`` ``(V,)`` of each."""
        if self.smoothing_weight is None:
            return values
        return values + self._smoothing_move(values, slot, shape)

    def _smoothing_move(self, values: torch.Tensor, slot: torch.Tensor, shape: tuple) -> torch.Tensor:
        delta = sparse.smoothing_delta(values, slot, tuple(shape), self.config.smoothing, self.codec.scale)
        return (SMOOTHING_GAIN * self.smoothing_weight).to(values.dtype) * delta

    def _smoothing_step(self, z: torch.Tensor, point_mask: torch.Tensor) -> torch.Tensor:
        """:meth:`smoothing_step_valid` on a padded ``z`` ``(B, N, P, D)``; padded slots as given."""
        if self.smoothing_weight is None:
            return z
        flat, slot = z.reshape(-1, z.size(-1)), point_mask.reshape(-1).nonzero().squeeze(1)
        move = self._smoothing_move(flat[slot], slot, point_mask.shape)
        return z + torch.zeros_like(flat).index_copy(0, slot, move).view_as(z)

    def _x0_from(self, x_scaled, raw, t, ab):
        if self.prediction is Prediction.X0:
            return x_scaled + raw
        if self.prediction is Prediction.EPSILON:
            return x_scaled - self.schedule.sigma(t, like=ab) * raw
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
        tangent_weight: float = 0.0,
        trust_weight: float = 1.0,
        draws: LossDraws | None = None,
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

        ``tangent_weight`` adds the same error on the segments between consecutive valid points
        (``x̂_0[i+1] - x̂_0[i]`` against the target's), a tangent term: rough corrections and wrong
        headings cost more than the point error alone says.

        A model with a trust head also trains it, with weight ``trust_weight``, on the correction
        the denoiser proposes at the deterministic start, detached, so the head learns to judge the
        denoiser without changing it (see :mod:`mapdiffusion.denoisers.trust`). It judges the
        scenes given the deterministic start in this pass; with none (``deterministic_fraction=0``
        or none drawn) it runs one more no-grad pass at that start for all of them.

        ``draws`` (from :meth:`draw_loss`) fixes the steps, the noise and the deterministic-start
        rows instead of drawing them from ``generator`` (``deterministic_fraction`` is then unused).

        Returns:
            A scalar tensor (0 with a gradient path when no point is valid).

        Raises:
            ValueError: ``deterministic_fraction`` outside ``[0, 1]``, a negative ``tangent_weight``
                or ``trust_weight``, ``draws`` that do not fit the batch (and the input checks).
        """
        if not 0.0 <= float(deterministic_fraction) <= 1.0:
            raise ValueError(f"deterministic_fraction must lie in [0, 1], got {deterministic_fraction!r}")
        for name, value in (("tangent_weight", tangent_weight), ("trust_weight", trust_weight)):
            if not (math.isfinite(float(value)) and float(value) >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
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
        start = None  # the scenes given the deterministic start, whose x̂_0 the trust head can judge
        if noise:
            if draws is None:
                draws = self.draw_loss(z_online.shape, generator, deterministic_fraction, x.dtype)
            self._check_draws(draws, z_online)
            t, eps, start = draws.t.to(x.device), draws.eps.to(device=x.device, dtype=x.dtype), draws.start
            if start is not None:
                start = start.to(x.device)
                t = torch.where(start, torch.full_like(t, self.truncation.t_trunc), t)
                eps = eps * (~start).to(eps.dtype).view(b, *([1] * (eps.dim() - 1)))
            x_scaled = z_online + self.schedule.sigma(t, like=z_online) * eps
        else:
            t = torch.full((b,), self.truncation.t_trunc, dtype=torch.long, device=x.device)
            x_scaled = z_online
            start = torch.ones(b, dtype=torch.bool, device=x.device)
        ctx = self._context(context_polylines, context_mask, b)
        x0_hat = self._x0_hat(x_scaled, t, element_mask, point_mask, cond, cond_mask, element_class, *ctx)
        if self.smoothing_weight is not None and start is not None:  # refine's step, on its rows
            x0_hat = self._smoothing_step(x0_hat, point_mask & start.view(b, 1, 1))
        ab = self.schedule.alpha_bar(t, like=z_online)
        x_t = ab.sqrt() * x_scaled
        pred = from_x0(x0_hat, x_t, ab, self.prediction)
        goal = from_x0(z_target, x_t, ab, self.prediction)
        total = self._reduce(((pred - goal) ** 2).sum(-1), point_mask, b)
        if tangent_weight > 0:
            segment = point_mask[..., 1:] & point_mask[..., :-1]
            d_pred = torch.diff(x0_hat, dim=-2)
            d_goal = torch.diff(z_target, dim=-2)
            total = total + tangent_weight * self._reduce(((d_pred - d_goal) ** 2).sum(-1), segment, b)
        if self.trust is not None and trust_weight > 0:
            masks = (element_mask, point_mask, cond, cond_mask, element_class, *ctx)
            target_x = x if target is None else target.masked_fill(~point_mask[..., None], 0.0)
            if start is not None and bool(start.any()):  # judge those scenes' x̂_0: no extra pass
                rows = lambda a: None if a is None else a[start]  # noqa: E731
                inputs = (rows(x), rows(z_online), rows(z_target), rows(target_x))
                masks = tuple(rows(a) for a in masks)
                trust = trust_steps.trust_loss(self, *inputs, masks, x0_hat[start].detach())
            else:
                trust = trust_steps.trust_loss(self, x, z_online, z_target, target_x, masks)
            total = total + trust_weight * trust
        return total

    def draw_loss(
        self,
        shape: tuple[int, ...] | torch.Size,
        generator: torch.Generator | None = None,
        deterministic_fraction: float = 0.0,
        dtype: torch.dtype = torch.float32,
    ) -> LossDraws:
        """The draws :meth:`loss` makes for a batch of latent ``shape`` ``(B, N, P, latent_dim)``,
        in the order it makes them (so the same generator state gives the same loss either way)."""
        b = shape[0]
        t = self.truncation.training_timesteps(b, generator=generator)
        eps = torch.randn(tuple(shape), generator=generator, dtype=dtype)
        start = None
        if deterministic_fraction > 0:
            start = torch.rand(b, generator=generator, dtype=torch.float64) < deterministic_fraction
        return LossDraws(t, eps, start)

    @staticmethod
    def _check_draws(draws: LossDraws, z: torch.Tensor) -> None:
        if tuple(draws.eps.shape) != tuple(z.shape) or tuple(draws.t.shape) != (z.shape[0],):
            raise ValueError(
                f"draws must hold t {(z.shape[0],)} and eps {tuple(z.shape)} (the latent batch), "
                f"got t {tuple(draws.t.shape)} and eps {tuple(draws.eps.shape)}"
            )
        if draws.start is not None and tuple(draws.start.shape) != (z.shape[0],):
            raise ValueError(f"draws.start must have shape {(z.shape[0],)}, got {tuple(draws.start.shape)}")

    def _reduce(self, err: torch.Tensor, mask: torch.Tensor, batch: int) -> torch.Tensor:
        err = err * mask.to(err.dtype)
        if self.config.loss_reduction == "sum":
            return err.sum() / max(batch, 1)
        return err.sum() / mask.sum().clamp(min=1)

    def _x0_at_start(self, z: torch.Tensor, masks: tuple) -> torch.Tensor:
        """``x̂_0`` of the deterministic start: the online latent itself, labelled ``t_trunc``."""
        t = torch.full((z.shape[0],), self.truncation.t_trunc, dtype=torch.long, device=z.device)
        return self._x0_hat(z, t, *masks)

    # ------------------------------------------------------------------ inference
    def _sample_latent(self, x_start, num_steps, sampler, eta, generator, masks, hold=None, first=None):
        """Walk the grid from ``x_start``. Elements outside ``hold`` (``(B, N)``, refined ones
        True) are shown to the network at their start state at every step and predict it, so with
        deterministic DDIM they stay put; a stochastic sampler's noise moves only the sampler's copy,
        which nothing reads. ``first`` is the already computed ``x̂_0`` of the first step."""
        grid = self.truncation.inference_timesteps(num_steps)
        pending = [] if first is None else [first]

        def denoise(xs, t):
            if hold is not None:
                xs = torch.where(hold[..., None, None], xs, x_start)
            x0 = pending.pop() if pending else self._x0_hat(xs, t, *masks)
            return x0 if hold is None else torch.where(hold[..., None, None], x0, xs)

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
        refine_elements: torch.Tensor | None = None,
        scene_gate: bool = True,
        end_stage: bool = True,
        spread_calibrator: bool = True,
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
            refine_elements: ``(B, N)`` bool, refine these elements and return the others bit
                for bit, in place of the trust head's verdict (for instance an oracle's).
            scene_gate: apply the fitted scene gate (``TrustConfig.scene_gate``,
                :meth:`~mapdiffusion.scene_gate.SceneGate.gate`); ``False`` ignores it (and a
                fitted end stage then moves the ends of every map).
            end_stage: apply the fitted end stage (``TrustConfig.end_stage``); ``False`` ignores it.
            spread_calibrator: return the fitted spread calibrator's spread
                (``TrustConfig.spread_calibrator``); ``False`` returns the head's and the stage's.

        With a trust head (``MapDiffusionConfig(trust=...)``) the head judges the correction the
        denoiser proposes at the deterministic start: the elements it trusts are refined, the
        others are shown to the network at their start state at every step and returned exactly.
        With a fitted end stage (``TrustConfig.end_stage``), on maps the gate opens every element
        the stage can move is returned as the online side of the head's choice (the online
        element or its smoothing) with its ends moved (:mod:`mapdiffusion.end_stage`); not with
        ``refine_elements``.
        """
        x, element_mask, point_mask = self._prepare("online", online, element_mask, point_mask)
        if start not in ("deterministic", "noised"):
            raise ValueError(f"start must be 'deterministic' or 'noised', got {start!r}")
        hold = None
        if refine_elements is not None:
            shape, device = tuple(element_mask.shape), element_mask.device
            hold = check_mask("refine_elements", refine_elements, shape, "(B, N)", device) & element_mask
        if x.shape[1] == 0:
            return RefineOutput(online.clone(), self.truncation.inference_timesteps(num_steps))
        ctx = self._context(context_polylines, context_mask, x.shape[0])
        masks = (element_mask, point_mask, cond, cond_mask, element_class, *ctx)
        if (
            self.trust is None
            and hold is None
            and sampler == "ddim"
            and eta == 0
            and sparse.is_sparse(point_mask)
        ):
            refined, timesteps = sparse.refine_valid_points(
                self, online, x, masks, num_steps, start, generator
            )
            return RefineOutput(refined, timesteps)
        z = self.codec.encode(x)
        x_start = z
        if start == "noised":
            eps = torch.randn(z.shape, generator=generator, dtype=z.dtype).to(z.device)
            x_start = z + self.noise_scale() * eps
        first = trust = spread = choice = judged = stage_spread = None
        if self.trust is not None:
            judged = trust_steps.verdict(self, online, z, masks, scene_gate)
            first = judged.x0 if start == "deterministic" else None
            trust, spread, choice = judged.trust, judged.spread, judged.choice
        if hold is not None:  # the caller's (oracle) verdict: refine these, return the others
            choice = torch.where(hold, REFINED, ONLINE)
        if choice is not None:
            choice = choice.masked_fill(~element_mask, ONLINE)
            hold = (choice == REFINED) | (choice == SMOOTHED_REFINED)
        out = self._sample_latent(x_start, num_steps, sampler, eta, generator, masks, hold, first)
        latent = self._smoothing_step(out.sample, point_mask)
        cands = None
        if choice is not None and self.config.trust is not None:
            cands = trust_steps.candidates(self, z, out.sample, point_mask)
            latent = trust_steps.pick(cands, choice)
        refined = self.codec.apply_refinement(x, z, latent)
        refined = torch.where(point_mask[..., None], refined, online)
        changed = moves = None
        if choice is not None:
            changed = choice != ONLINE
            refined = torch.where(changed[..., None, None], refined, online)
        head_spread = spread
        if (
            end_stage
            and cands is not None
            and refine_elements is None
            and self.end_stage is not None
            and bool(self.end_stage.fitted)
        ):
            refined, changed, moves, spread, stage_spread = trust_steps.end_stage(
                self, online, x, z, cands, choice, judged.opened, masks, refined, changed, spread
            )
        gate_p = None if judged is None else judged.gate_probability
        spread, features = trust_steps.calibrate(
            self,
            refined,
            (spread, head_spread, stage_spread),
            moves,
            gate_p,
            choice,
            masks,
            spread_calibrator,
        )
        return RefineOutput(refined, out.timesteps, changed, trust, spread, choice, moves, features)

    def refine_points(
        self,
        values: torch.Tensor,
        slot: torch.Tensor,
        element_mask: torch.Tensor,
        point_mask: torch.Tensor,
        num_steps: int = 1,
        start: str = "deterministic",
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """:meth:`refine` of a map given as its valid points alone, bit for bit ``refine``'s result
        there: ``values`` ``(V, D)`` are the points at the flat indices ``slot`` ``(V,)`` into a
        ``(B, N, P)`` map, one for each valid point (``point_mask & element_mask``). A mostly padded
        map (a whole QCNet map) is refined without building its padded layout, unless a subclass
        overrides :meth:`refine` (then that is called on the padded map). Returns ``(V, D)``.

        Raises:
            ValueError: shapes that do not fit, a ``slot`` that misses or repeats a valid point,
                or NaN / inf in ``values``.
        """
        direct = type(self).refine is MapDiffusion.refine  # a subclass's own refine is called
        return sparse.refine_flat(
            self, values, slot, element_mask, point_mask, num_steps, start, generator, direct
        )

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
        """K hypotheses from K independent noised starts, and their per-point spread.

        With a trust head, the elements it does not trust (judged at the deterministic start, as
        in :meth:`refine`) are returned exactly in every hypothesis, with zero spread.
        """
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
        z_single = self.codec.encode(x)
        hold = choice = None
        if self.trust is not None:
            single = (element_mask, point_mask, cond, cond_mask, element_class, *ctx)
            _, logits, _ = trust_steps.judge(self, z_single, single)
            choice = rep(logits.argmax(-1).masked_fill(~element_mask, ONLINE))
            hold = (choice == REFINED) | (choice == SMOOTHED_REFINED)
        out = self._sample_latent(
            z + self.noise_scale() * eps, num_steps, sampler, eta, generator, masks, hold
        )
        final = self._smoothing_step(out.sample, masks[1])
        if choice is not None:  # held elements pick a candidate built from z alone
            final = trust_steps.pick(trust_steps.candidates(self, z, out.sample, masks[1]), choice)
        samples = self.codec.apply_refinement(xk, z, final).reshape(k, b, *x.shape[1:])
        z_mean = final.reshape(k, b, *z.shape[1:]).mean(0)
        mean = self.codec.apply_refinement(x, z_single, z_mean)
        lin = list(self.codec.linear_dims)
        spread = ((samples - mean[None])[..., lin] ** 2).sum(-1).mean(0).sqrt()
        valid = point_mask[..., None]
        if hold is not None:  # held elements: one value in every sample, however a mean rounds
            kept = ~hold[:b, :, None, None]
            changed = (choice[:b] != ONLINE)[:, :, None, None]
            valid = valid & changed
            mean = torch.where(kept & changed, samples[0], mean)
        samples = torch.where(valid[None], samples, online[None])
        mean = torch.where(valid, mean, online)
        spread = spread.masked_fill(~point_mask, 0.0)
        if hold is not None:
            spread = spread.masked_fill(~hold[:b, :, None], 0.0)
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
