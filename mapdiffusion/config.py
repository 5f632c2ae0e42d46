"""Configuration of :class:`~mapdiffusion.MapDiffusion`: frozen, JSON-serialisable, versioned with the weights."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from mapdiffusion.codecs import FeatureCodec, cartesian, codec_from_dict
from mapdiffusion.denoisers import DenoiserConfig
from mapdiffusion.denoisers.trust import TrustConfig
from mapdiffusion.schedules import BetaSchedule, Prediction


@dataclass(frozen=True)
class ScheduleConfig:
    """The forward process: see :class:`~mapdiffusion.schedules.NoiseSchedule`."""

    kind: str = BetaSchedule.LINEAR.value
    num_train_timesteps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 2e-2
    zero_terminal_snr: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", BetaSchedule(self.kind).value)


@dataclass(frozen=True)
class MapDiffusionConfig:
    """Everything that defines a map-diffusion model.

    Args:
        codec: maps physical features to the latent the denoiser works in.
        denoiser: the core; its ``latent_dim`` is taken from the codec when left ``None``.
        schedule: the forward process.
        t_trunc: truncation step; training uses ``t ∈ [1, t_trunc]``, refinement starts there.
            Choose it so that the noise at ``t_trunc`` (``σ = sqrt((1-ᾱ)/ᾱ)`` in latent units,
            see :meth:`MapDiffusion.noise_scale`) matches the online map's error in latent units;
            :meth:`~mapdiffusion.schedules.NoiseSchedule.timestep_for_noise` finds that step. The
            default, 10 steps of the linear schedule, is ``σ ≈ 0.032``: about 1 m along x and 0.5 m
            along y with the default Cartesian codec, the error scale of a typical online mapper.
        prediction: what the network predicts: ``"x0"`` (the paper's), ``"epsilon"`` or ``"v"``.
        loss_reduction: ``"mean"`` — squared error summed over the D latent channels and averaged
            over valid points; ``"sum"`` — summed over valid points and elements of each scene and
            averaged over scenes (eq. 7 of the paper, whose scale grows with N).
        min_points: the fewest points an element may have. Polylines need 2 (a single point has
            no direction, so P = 1 is refused by default); set 1 for set-valued inputs whose
            "elements" are single vectors, such as the incoming edges of a polygon.
        trust: build a :class:`~mapdiffusion.denoisers.trust.TrustHead` that decides per element
            whether to apply the correction and predicts each returned point's error; ``None``
            refines every element and predicts no error.
        smoothing: ``λ`` (the codec's physical length unit cubed, m³ for Cartesian maps: a cubic
            smoothing spline's strength per unit of length) of a learned smoothing step after the
            denoiser: :meth:`MapDiffusion.refine` returns ``x̂ + g·(S_λ(x̂) - x̂)`` on the linear
            channels, ``S_λ`` the smoothing spline of :mod:`mapdiffusion.smoothing` and ``g`` one
            learned number that starts at 0 (a fresh model is still the identity), trained on the
            deterministic-start rows of :meth:`MapDiffusion.loss` (``deterministic_fraction > 0``).
            0 (the default) builds no step. Needs linear channels, and no ``trust`` head (which
            has its own smoothed candidates).
    """

    codec: FeatureCodec = field(default_factory=cartesian)
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    t_trunc: int = 10
    prediction: str = Prediction.X0.value
    loss_reduction: str = "mean"
    min_points: int = 2
    trust: TrustConfig | None = None
    smoothing: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "prediction", Prediction(self.prediction).value)
        if not (0.0 <= float(self.smoothing) < float("inf")):
            raise ValueError(f"smoothing must be a finite number >= 0, got {self.smoothing!r}")
        if self.smoothing > 0 and (self.trust is not None or not self.codec.linear_dims):
            raise ValueError(
                "smoothing > 0 needs a codec with linear channels and no trust head (whose "
                f"candidates are smoothed by trust.smoothing); got trust={self.trust!r}, "
                f"linear channels {self.codec.linear_dims}"
            )
        if self.loss_reduction not in ("mean", "sum"):
            raise ValueError(f"loss_reduction must be 'mean' or 'sum', got {self.loss_reduction!r}")
        latent = self.codec.latent_dim
        if self.denoiser.latent_dim is None:
            object.__setattr__(self, "denoiser", dataclasses.replace(self.denoiser, latent_dim=latent))
        elif self.denoiser.latent_dim != latent:
            raise ValueError(
                f"denoiser.latent_dim={self.denoiser.latent_dim} does not match the codec's latent_dim={latent}"
            )
        if self.min_points not in (1, 2):
            raise ValueError(f"min_points must be 1 or 2, got {self.min_points}")
        if not 1 <= self.t_trunc <= self.schedule.num_train_timesteps:
            raise ValueError(
                f"t_trunc must lie in [1, {self.schedule.num_train_timesteps}], got {self.t_trunc}"
            )
        if self.schedule.zero_terminal_snr and self.t_trunc == self.schedule.num_train_timesteps:
            raise ValueError(
                "t_trunc = T with a zero-terminal-SNR schedule starts from ᾱ = 0; truncate earlier"
            )

    def to_dict(self) -> dict:
        return {
            "codec": self.codec.to_dict(),
            "denoiser": self.denoiser.to_dict(),
            "schedule": dataclasses.asdict(self.schedule),
            "t_trunc": self.t_trunc,
            "prediction": self.prediction,
            "loss_reduction": self.loss_reduction,
            "min_points": self.min_points,
            "trust": None if self.trust is None else self.trust.to_dict(),
            "smoothing": self.smoothing,
        }

    @classmethod
    def from_dict(cls, data: dict) -> MapDiffusionConfig:
        data = dict(data)
        trust = data.pop("trust", None)  # absent from checkpoints written before the trust head
        if trust is not None:  # written before these options: per-point λ, no geometry features
            trust = {"smoothing_unit": "point", "geometry": False, "spread_inputs": "shared", **trust}
        return cls(
            trust=None if trust is None else TrustConfig(**trust),
            codec=codec_from_dict(data.pop("codec")),
            denoiser=DenoiserConfig(**data.pop("denoiser")),
            schedule=ScheduleConfig(**data.pop("schedule")),
            **data,
        )
