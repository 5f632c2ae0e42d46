"""One codec for every coordinate system: scaled linear features, angles as (sin, cos), carried features.

The denoiser works in a normalised latent space. A codec maps physical map features — metres,
radians, attributes — into it and back:

* *linear* features (positions, distances; m) are divided by a scale, so that a crop or a radius maps
  to about ±1;
* *angle* features (rad) become ``(sin, cos)`` pairs: a raw radian is never Gaussian-noised, so the
  wrap at ±π never tears a sample apart;
* *carried* features (type one-hots, polyline ids, anything not to be denoised) are left out of the
  latent and copied back from the input on decode: nothing the user gave is lost.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap radians to ``[-π, π)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


@dataclass(frozen=True)
class FeatureCodec:
    """Encode ``(..., input_dim)`` physical features to ``(..., latent_dim)`` and back.

    Args:
        input_dim: number of physical feature channels ``D_in``.
        scale: one positive scale per linear channel (in the channel's unit), in channel order.
        angle_dims: channels holding angles (rad).
        carry_dims: channels copied through untouched (not denoised).
        nonnegative_dims: linear channels that are non-negative by definition (e.g. a distance); the
            decoded value is projected onto ``[0, ∞)``.
        name: a label saved with the config (``"cartesian"``, ``"polar"``, ``"vectornet"``).

    Shapes:
        ``encode``: ``(..., input_dim) -> (..., latent_dim)`` with
        ``latent_dim = #linear + 2·#angles``; ``decode`` the reverse.
    """

    input_dim: int
    scale: tuple[float, ...]
    angle_dims: tuple[int, ...] = ()
    carry_dims: tuple[int, ...] = ()
    nonnegative_dims: tuple[int, ...] = ()
    name: str = "features"

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale", tuple(float(s) for s in self.scale))
        for field in ("angle_dims", "carry_dims", "nonnegative_dims"):
            object.__setattr__(self, field, tuple(int(d) for d in getattr(self, field)))
        special = set(self.angle_dims) | set(self.carry_dims)
        if len(special) != len(self.angle_dims) + len(self.carry_dims):
            raise ValueError(f"angle_dims {self.angle_dims} and carry_dims {self.carry_dims} overlap")
        if any(not 0 <= d < self.input_dim for d in special | set(self.nonnegative_dims)):
            raise ValueError(f"feature indices must lie in [0, {self.input_dim}), got {sorted(special)}")
        if len(self.scale) != len(self.linear_dims):
            raise ValueError(
                f"scale needs one entry per linear channel {self.linear_dims}, got {len(self.scale)}"
            )
        if any(not (s > 0 and math.isfinite(s)) for s in self.scale):
            raise ValueError(f"scale entries must be positive and finite, got {self.scale}")
        if not set(self.nonnegative_dims) <= set(self.linear_dims):
            raise ValueError(f"nonnegative_dims {self.nonnegative_dims} must be linear channels")
        if not self.linear_dims and not self.angle_dims:
            raise ValueError("a codec needs at least one linear or angle channel to denoise")

    @property
    def linear_dims(self) -> tuple[int, ...]:
        special = set(self.angle_dims) | set(self.carry_dims)
        return tuple(d for d in range(self.input_dim) if d not in special)

    @property
    def latent_dim(self) -> int:
        return len(self.linear_dims) + 2 * len(self.angle_dims)

    def to_dict(self) -> dict:
        return asdict(self)

    def _scale(self, like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(self.scale, dtype=like.dtype, device=like.device)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Physical features ``(..., input_dim)`` → latent ``(..., latent_dim)``."""
        parts = []
        if self.linear_dims:
            parts.append(x[..., list(self.linear_dims)] / self._scale(x))
        if self.angle_dims:
            angles = x[..., list(self.angle_dims)]
            parts += [torch.sin(angles), torch.cos(angles)]
        return torch.cat(parts, dim=-1)

    def _split(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n_lin, n_ang = len(self.linear_dims), len(self.angle_dims)
        lin = z[..., :n_lin] * self._scale(z)
        ang = torch.atan2(z[..., n_lin : n_lin + n_ang], z[..., n_lin + n_ang :])
        return lin, ang

    def decode(self, z: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Latent ``(..., latent_dim)`` → physical ``(..., input_dim)``; carried channels from ``like``."""
        lin, ang = self._split(z)
        out = like.clone()
        if self.linear_dims:
            out[..., list(self.linear_dims)] = lin
        if self.angle_dims:
            out[..., list(self.angle_dims)] = ang
        return self._project(out)

    def apply_refinement(self, x: torch.Tensor, z: torch.Tensor, z_refined: torch.Tensor) -> torch.Tensor:
        """Move the physical ``x`` by the change from ``z = encode(x)`` to ``z_refined``.

        The change is taken in physical units (angles by their wrapped difference) and added to
        ``x``, so an unchanged latent returns ``x`` bit for bit, and carried channels are kept.
        """
        lin, ang = self._split(z_refined)
        lin0, ang0 = self._split(z)
        out = x.clone()
        if self.linear_dims:
            idx = list(self.linear_dims)
            out[..., idx] = x[..., idx] + (lin - lin0)
        if self.angle_dims:
            idx = list(self.angle_dims)
            moved = x[..., idx] + wrap_angle(ang - ang0)
            out[..., idx] = torch.where(moved.abs() > math.pi, wrap_angle(moved), moved)
        return self._project(out)

    def _project(self, x: torch.Tensor) -> torch.Tensor:
        if self.nonnegative_dims:
            idx = list(self.nonnegative_dims)
            x[..., idx] = x[..., idx].clamp(min=0)
        return x


def cartesian(scale: tuple[float, ...] = (30.0, 15.0)) -> FeatureCodec:
    """Cartesian points (m), normalised per axis; the default is the 60 m × 30 m online-map crop."""
    return FeatureCodec(input_dim=len(scale), scale=scale, name="cartesian")


def polar(
    distance_scale: float = 50.0,
    extra_scales: tuple[float, ...] = (),
) -> FeatureCodec:
    """QCNet-style relative descriptors ``[distance (m), angle (rad), Δheading (rad), extra…]``.

    ``extra_scales`` adds linear channels after the angles (e.g. the height difference of QCNet's
    3-D Argoverse 2 input).
    """
    return FeatureCodec(
        input_dim=3 + len(extra_scales),
        scale=(distance_scale, *extra_scales),
        angle_dims=(1, 2),
        nonnegative_dims=(0,),
        name="polar",
    )


def vectornet(num_attributes: int = 0, scale: tuple[float, float] = (30.0, 15.0)) -> FeatureCodec:
    """VectorNet vectors ``[x_start, y_start, x_end, y_end, attributes…]`` (m); attributes are carried."""
    sx, sy = scale
    return FeatureCodec(
        input_dim=4 + num_attributes,
        scale=(sx, sy, sx, sy),
        carry_dims=tuple(range(4, 4 + num_attributes)),
        name="vectornet",
    )


def codec_from_dict(config: dict) -> FeatureCodec:
    """Rebuild a codec from :meth:`FeatureCodec.to_dict`."""
    return FeatureCodec(**config)
