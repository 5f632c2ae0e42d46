"""The trust head: per element, which candidate to return; per point, how wrong the result is.

An MSE-trained refiner returns the posterior mean, and on a map that looks nearly clean that mean is
a small shrunken correction, not zero: it moves a correct map. The trust head judges the correction
instead of making it. It reads the online map (latent) and the correction the denoiser proposes at
the deterministic start, and returns

* per element, **logits over candidates** (:data:`CANDIDATES`): the online element itself (returned
  bit for bit: an element judged clean starts, in diffusion terms, at ``t = 0``), the refinement,
  and with ``smoothing > 0`` the two smoothed by a discrete smoothing spline
  (:func:`~mapdiffusion.smoothing.whittaker_smooth`). The most probable candidate is returned;
* a per-point **spread** (the physical units of the codec's linear channels, m for Cartesian maps):
  the predicted root-mean-square error ``sqrt(E‖x̂ - x‖²)`` of the point the model returns.

It is trained beside the denoiser (see :meth:`~mapdiffusion.MapDiffusion.loss`) on detached
inputs, so it learns to judge the denoiser without changing it: the choice by its expected regret
(the probability it puts on each candidate times that candidate's excess error over the best
one's, the error being the summed distance to the truth of its points and of its segments between
consecutive points, so that headings count too; its most probable candidate minimises that
expected error), the
spread by the Gaussian negative log-likelihood of the error of the map actually returned.

Permutation-equivariant across elements (pooling only), ordered along points.

Shapes:
    z, correction ``(B, N, P, D)`` latent; element_mask ``(B, N)``; point_mask ``(B, N, P)``;
    element_class ``(B, N)`` int → logits ``(B, N, C)``, log_spread ``(B, N, P)``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from einops import rearrange
from torch import nn

from mapdiffusion.denoisers.layers import masked_mean
from mapdiffusion.smoothing import length_lambda, whittaker_smooth

CANDIDATES = ("online", "refined", "smoothed online", "smoothed refinement")
"""What the head chooses from, by index; the last two exist only with ``smoothing > 0``."""
ONLINE, REFINED, SMOOTHED_ONLINE, SMOOTHED_REFINED = range(4)
SMOOTHING_UNITS = ("length", "point")
SPREAD_INPUTS = ("invariant", "shared")


@dataclass(frozen=True)
class TrustConfig:
    """Configuration of the :class:`TrustHead`; JSON-serialisable and saved with the weights.

    Args:
        hidden_dim: width of its point and element features.
        smoothing: ``λ`` of the smoothing-spline candidates, on the codec's linear channels; 0
            offers only the online element and its refinement.
        smoothing_unit: what ``smoothing`` is per. ``"length"`` (the default): per unit of length
            cubed, in the codec's physical units (m³ for Cartesian maps), like a cubic smoothing
            spline over arc length: each element gets ``λ / h³`` per point spacing, ``h`` its mean
            physical distance between consecutive points (:func:`~mapdiffusion.smoothing.length_lambda`),
            so a short crossing is smoothed as hard per metre as a long boundary. ``"point"``: per
            point spacing, the same for every element (checkpoints written before this option
            load with it).
        geometry: also read, per point, its range (the norm of the linear latent channels) and the
            log of its element's latent length. The error of an online map grows with range, and a
            truncated element's error with its length; a small head trained beside the denoiser
            does not work these out from the raw coordinates (checkpoints written before this
            option load without it).
        spread_inputs: what the spread reads. ``"invariant"`` (the default): its own small network
            on the element's geometry only, quantities that stay the same when the map is turned
            about the ego or mirrored: each point's range and its element's mean range, the
            element's length (and its log), the point's place along it, and the element's class.
            It ranks which points of a map are likely wrong (far, long, at an end); it does not
            read how rough the map looks or how large the proposed correction is, which in
            training say how bad the whole map is and, on maps of one quality, only add noise to
            the ranking (the place-held-out validation: Spearman 0.30 without them, 0.24 with).
            The choice's features still learn to predict each point's error, as an auxiliary
            task that is trained and not returned: without it the choice of ``bench-map
            --quality`` never picked the refinement (validation L2 1.405 against 1.262 m).
            ``"shared"``: the spread is that auxiliary one, read from the choice's point features,
            raw coordinates included (checkpoints written before this option).
        scene_gate: add a :class:`~mapdiffusion.scene_gate.SceneGate` (Cartesian maps in metres):
            where it judges a whole map untruncated, every element keeps the online side of the
            head's choice. Fitted after training (:func:`~mapdiffusion.scene_gate.fit_scene_gate`);
            until then it is open everywhere.
        end_stage: add an :class:`~mapdiffusion.end_stage.EndStage` (needs ``scene_gate``): where
            the gate opens, every element it can move is returned as the online side of the
            head's choice with its ends moved to where the stage puts them. Fitted after training
            (:func:`~mapdiffusion.end_stage.fit_end_stage`); until then it moves nothing.
        spread_calibrator: add a :class:`~mapdiffusion.spread_calibration.SpreadCalibrator`: one
            model of each returned point's error over the head's spread, the end stage's and
            what each moved (:mod:`mapdiffusion.spread_calibration`). Fitted after the gate and the
            stage (:func:`~mapdiffusion.spread_calibration.fit_spread_calibrator`); until then the
            spread is the head's and the stage's, as without it.
        gate_threshold: the gate opens above this probability that the map is truncated.
        gate_crop: the mapper's crop ``((xmin, xmax), (ymin, ymax))`` (m); ends within
            ``gate_border_m`` of its edge are clipped, not cut, and the gate does not read them.
    """

    hidden_dim: int = 64
    smoothing: float = 0.0
    smoothing_unit: str = "length"
    geometry: bool = True
    spread_inputs: str = "invariant"
    scene_gate: bool = False
    end_stage: bool = False
    spread_calibrator: bool = False
    gate_threshold: float = 0.5
    # the online-mapping crop, mapdiffusion.evaluation's DEFAULT_CROP (not imported: the core stays light)
    gate_crop: tuple[tuple[float, float], tuple[float, float]] = ((-30.0, 30.0), (-15.0, 15.0))
    gate_border_m: float = 1.0

    def __post_init__(self) -> None:
        if self.hidden_dim < 1:
            raise ValueError(f"hidden_dim must be >= 1, got {self.hidden_dim}")
        if not (0.0 <= float(self.smoothing) < float("inf")):
            raise ValueError(f"smoothing must be a finite number >= 0, got {self.smoothing!r}")
        if self.smoothing_unit not in SMOOTHING_UNITS:
            raise ValueError(f"smoothing_unit must be one of {SMOOTHING_UNITS}, got {self.smoothing_unit!r}")
        if self.spread_inputs not in SPREAD_INPUTS:
            raise ValueError(f"spread_inputs must be one of {SPREAD_INPUTS}, got {self.spread_inputs!r}")
        if self.end_stage and not self.scene_gate:
            raise ValueError("end_stage acts where the scene gate opens: it needs scene_gate=True")
        if not 0.0 < float(self.gate_threshold) < 1.0:
            raise ValueError(f"gate_threshold must lie in (0, 1), got {self.gate_threshold!r}")
        try:  # a JSON round trip gives lists
            crop = tuple((float(lo), float(hi)) for lo, hi in self.gate_crop)
        except (TypeError, ValueError):
            crop = ()
        if len(crop) != 2 or not all(lo < hi for lo, hi in crop):
            raise ValueError(
                f"gate_crop must be ((xmin, xmax), (ymin, ymax)) with min < max, got {self.gate_crop!r}"
            )
        object.__setattr__(self, "gate_crop", crop)
        if not float(self.gate_border_m) >= 0.0:
            raise ValueError(f"gate_border_m must be >= 0, got {self.gate_border_m!r}")

    @property
    def num_candidates(self) -> int:
        return 4 if self.smoothing > 0 else 2

    def to_dict(self) -> dict:
        return asdict(self)


def _first_difference(z: torch.Tensor, point_mask: torch.Tensor) -> torch.Tensor:
    """``z[i+1] - z[i]`` along P where both points are valid, else 0; the last point repeats it."""
    d1 = torch.zeros_like(z)
    both = (point_mask[..., 1:] & point_mask[..., :-1])[..., None].to(z.dtype)
    d1[..., :-1, :] = (z[..., 1:, :] - z[..., :-1, :]) * both
    d1[..., -1, :] = d1[..., -2, :] if z.shape[-2] > 1 else 0.0
    return d1


def _second_difference(z: torch.Tensor, point_mask: torch.Tensor) -> torch.Tensor:
    """``z[i-1] - 2 z[i] + z[i+1]`` along P where all three points are valid, else 0 (roughness)."""
    d2 = torch.zeros_like(z)
    inner = point_mask[..., :-2] & point_mask[..., 1:-1] & point_mask[..., 2:]
    d2[..., 1:-1, :] = (z[..., :-2, :] - 2 * z[..., 1:-1, :] + z[..., 2:, :]) * inner[..., None].to(z.dtype)
    return d2


def smoothed(
    z: torch.Tensor, point_mask: torch.Tensor, config: TrustConfig, scale: tuple[float, ...]
) -> torch.Tensor:
    """A smoothing candidate: :func:`smooth_linear` with ``config.smoothing`` in
    ``config.smoothing_unit``."""
    return smooth_linear(z, point_mask, config.smoothing, config.smoothing_unit, scale)


def smooth_linear(
    z: torch.Tensor, point_mask: torch.Tensor, lam: float, unit: str, scale: tuple[float, ...]
) -> torch.Tensor:
    """The first ``len(scale)`` (linear) latent channels of ``z`` smoothed along P with ``lam`` per
    ``unit`` (``"length"``: per physical length cubed; ``"point"``: per point spacing); ``scale`` is
    the codec's physical unit per latent unit of each of those channels, for the spacing of
    ``"length"``. The other channels (angles) are returned as they are.

    Shapes:
        z ``(B, N, P, D)``, point_mask ``(B, N, P)`` → ``(B, N, P, D)``.
    """
    n_lin = len(scale)
    if unit == "length" and lam > 0:
        physical = z[..., :n_lin] * torch.tensor(scale, dtype=z.dtype, device=z.device)
        lam = length_lambda(physical, point_mask, lam)
    return torch.cat([whittaker_smooth(z[..., :n_lin], point_mask, lam), z[..., n_lin:]], dim=-1)


class TrustHead(nn.Module):
    """Candidate logits and spread from the online latent and the proposed correction.

    Args:
        config: its width and smoothing (which sets the number of candidates).
        latent_dim: ``D`` of the latent.
        num_classes: element classes embedded (0: none).
        feature_scale: latent length that maps to 1 in its inputs (the noise scale at
            ``t_trunc``: corrections and roughness are that small).
        spread_scale: the physical length its spread starts at (the noise scale in physical units).
        num_linear: the leading latent channels that are lengths (the codec's linear channels), for
            the range feature; all of them by default.
    """

    def __init__(
        self,
        config: TrustConfig,
        latent_dim: int,
        num_classes: int,
        feature_scale: float,
        spread_scale: float,
        num_linear: int | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        h = config.hidden_dim
        self.feature_scale = float(feature_scale)
        self.log_spread_offset = float(torch.log(torch.tensor(spread_scale)))
        self.num_linear = latent_dim if num_linear is None else int(num_linear)
        extra = 5 if config.geometry else 3
        self.point = nn.Sequential(
            nn.Linear(4 * latent_dim + extra, h), nn.GELU(), nn.Linear(h, h), nn.GELU()
        )
        self.class_emb = nn.Embedding(num_classes, 2 * h) if num_classes else None
        self.element = nn.Sequential(nn.Linear(4 * h, h), nn.GELU(), nn.Linear(h, h), nn.GELU())
        self.choice = nn.Linear(h, config.num_candidates)
        # from the choice's features: the spread of "shared"; with "invariant" an auxiliary task,
        # trained and never returned, that teaches those features how wrong each point is
        self.spread = nn.Sequential(nn.Linear(2 * h, h), nn.GELU(), nn.Linear(h, 1))
        if config.spread_inputs == "invariant":
            self.spread_point = nn.Sequential(nn.Linear(6, h), nn.GELU(), nn.Linear(h, h), nn.GELU())
            self.spread_class = nn.Embedding(num_classes, h) if num_classes else None
            self.spread_out = nn.Linear(h, 1)

    def forward(
        self,
        z: torch.Tensor,
        correction: torch.Tensor,
        element_mask: torch.Tensor,
        point_mask: torch.Tensor,
        element_class: torch.Tensor | None = None,
        aux: bool = False,
    ) -> tuple[torch.Tensor, ...]:
        """``(logits, log_spread)``, and with ``aux`` (training) the auxiliary log spread of
        ``spread_inputs="invariant"`` after them (nothing more with ``"shared"``)."""
        b, n, p, _ = z.shape
        pm = point_mask & element_mask[..., None]
        s = self.feature_scale
        size = correction.norm(dim=-1, keepdim=True) / s
        along = torch.linspace(0.0, 1.0, p, dtype=z.dtype, device=z.device).expand(b, n, p)[..., None]
        d1 = _first_difference(z, pm)
        length = d1[..., :-1, :].norm(dim=-1).sum(-1)[..., None, None].expand(b, n, p, 1)
        parts = [z, d1, correction / s, _second_difference(z, pm) / s, size, along, length]
        if self.config.geometry:
            parts += [z[..., : self.num_linear].norm(dim=-1, keepdim=True), torch.log1p(length)]
        feats = torch.cat(parts, dim=-1)
        h = self.point(feats.masked_fill(~pm[..., None], 0.0))
        big = torch.finfo(h.dtype).max
        pooled_max = h.masked_fill(~pm[..., None], -big).amax(2)
        pooled_max = pooled_max.masked_fill(~pm.any(-1)[..., None], 0.0)
        e = torch.cat([masked_mean(h, pm, dim=2), pooled_max], dim=-1)
        if self.class_emb is not None and element_class is not None:
            e = e + self.class_emb(element_class.clamp(0, self.class_emb.num_embeddings - 1))
        scene = masked_mean(e, element_mask, dim=1)
        e = self.element(torch.cat([e, scene[:, None].expand_as(e)], dim=-1))
        logits = self.choice(e)
        spreads = []
        if self.config.spread_inputs == "invariant":
            spreads.append(self._invariant_spread(z, pm, along, length, element_class))
        if aux or not spreads:
            spreads.append(self.spread(torch.cat([h, e[:, :, None].expand(b, n, p, -1)], dim=-1)))
        spreads = [
            (rearrange(x, "b n p 1 -> b n p") + self.log_spread_offset).masked_fill(~pm, 0.0) for x in spreads
        ]
        return logits.masked_fill(~element_mask[..., None], 0.0), *spreads

    def _invariant_spread(self, z, pm, along, length, element_class) -> torch.Tensor:
        """``(B, N, P, 1)`` log spread from the element's geometry alone (``spread_inputs``)."""
        b, n, p, _ = z.shape
        point_range = z[..., : self.num_linear].norm(dim=-1, keepdim=True)
        element_range = masked_mean(point_range, pm, dim=2)[:, :, None].expand(b, n, p, 1)
        parts = [point_range, element_range, length, torch.log1p(length), along, (along - 0.5).abs()]
        g = self.spread_point(torch.cat(parts, dim=-1).masked_fill(~pm[..., None], 0.0))
        if self.spread_class is not None and element_class is not None:
            cls = element_class.clamp(0, self.spread_class.num_embeddings - 1)
            g = g + self.spread_class(cls)[:, :, None]
        return self.spread_out(g)
