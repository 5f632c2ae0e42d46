"""The refiner each QCNet stage needs: its codec, a sensible default, and the checks that it fits.

=========  ==========================================  =======================================
stage      rows (host order)                           codec (latent order)
=========  ==========================================  =======================================
pt2pl      ``[|d_xy|, angle, (d_z,) Δheading]``        ``polar(distance_scale, (height_scale,))``
pl2pl      same, over the merged polygon edges         same, ``min_points = 1`` (set-valued)
cart       ``[x, y, (z,) (orientation)]``              Cartesian scales, orientation an angle
=========  ==========================================  =======================================

``(d_z)`` and ``(z)`` appear for ``input_dim = 3`` (Argoverse 2 with heights); the adapter moves
``d_z`` behind the angles so that the rows fit :func:`~mapdiffusion.codecs.polar`.
"""

from __future__ import annotations

import torch

from mapdiffusion.codecs import FeatureCodec, polar
from mapdiffusion.config import MapDiffusionConfig
from mapdiffusion.denoisers import DenoiserConfig
from mapdiffusion.diffusion import MapDiffusion

_CONFIG_FIELDS = ("schedule", "t_trunc", "prediction", "loss_reduction")
_DISTANCE_SCALES = {"pt2pl": 20.0, "pl2pl": 50.0}


def stage_codec(
    stage: str,
    input_dim: int,
    *,
    distance_scale: float | None = None,
    height_scale: float = 2.0,
    position_scale: tuple[float, ...] | None = None,
    orientation: bool = True,
) -> FeatureCodec:
    """The codec of a stage's rows.

    Args:
        stage: ``"pt2pl"``, ``"pl2pl"`` or ``"cart"``.
        input_dim: the encoder's ``input_dim`` (2 or 3).
        distance_scale: metres mapped to 1 for the descriptor distance (pt2pl 20 m, pl2pl 50 m
            when None; use about ``pl2pl_radius / 3`` for pl2pl).
        height_scale: metres mapped to 1 for ``d_z`` or ``z`` (``input_dim = 3`` only).
        position_scale: cart: metres mapped to 1 per coordinate (``(30, 15[, height_scale])``
            when None, the 60 m x 30 m crop).
        orientation: cart: refine the point orientation (rad) as an angle channel too.

    Raises:
        ValueError: an unknown stage, an ``input_dim`` other than 2 or 3, or a
            ``position_scale`` without ``input_dim`` entries.
    """
    if input_dim not in (2, 3):
        raise ValueError(f"input_dim must be 2 or 3, got {input_dim}")
    extra = (height_scale,) if input_dim == 3 else ()
    if stage in _DISTANCE_SCALES:
        scale = _DISTANCE_SCALES[stage] if distance_scale is None else distance_scale
        return polar(distance_scale=scale, extra_scales=extra)
    if stage != "cart":
        raise ValueError(f"stage must be 'pt2pl', 'pl2pl' or 'cart', got {stage!r}")
    scale = (30.0, 15.0, *extra) if position_scale is None else tuple(position_scale)
    if len(scale) != input_dim:
        raise ValueError(f"position_scale must have input_dim={input_dim} entries, got {len(scale)}")
    return FeatureCodec(
        input_dim=input_dim + int(orientation),
        scale=scale,
        angle_dims=(input_dim,) if orientation else (),
        name="cartesian",
    )


def default_diffusion(stage: str, input_dim: int, core: str = "transformer", **kw: object) -> MapDiffusion:
    """A freshly built refiner for one stage (so the wrapped encoder is unchanged until trained).

    Args:
        stage: ``"pt2pl"``, ``"pl2pl"`` or ``"cart"``.
        input_dim: the encoder's ``input_dim`` (2 or 3).
        core: ``"transformer"`` or ``"unet1d"`` (pt2pl and cart only: pl2pl rows are sets of
            single vectors, with no ordered axis to convolve along).
        **kw: codec options of :func:`stage_codec` (``distance_scale``, ``height_scale``,
            ``position_scale``, ``orientation``); :class:`~mapdiffusion.MapDiffusionConfig`
            fields (``t_trunc``, ``prediction``, ``loss_reduction``, ``schedule``); the rest go
            to :class:`~mapdiffusion.denoisers.DenoiserConfig` (``hidden_dim``, ``depth``, ...).

    Returns:
        The :class:`~mapdiffusion.MapDiffusion`; pl2pl's has ``min_points = 1``.

    Raises:
        ValueError: an unknown stage or core, or pl2pl with ``core="unet1d"``.
        TypeError: an unknown keyword.
    """
    if stage == "pl2pl" and core != "transformer":
        raise ValueError(
            f"pl2pl refines unordered sets of edge descriptors (P = 1); use core='transformer', got {core!r}"
        )
    codec_kw = {
        k: kw.pop(k) for k in ("distance_scale", "height_scale", "position_scale", "orientation") if k in kw
    }
    config_kw = {k: kw.pop(k) for k in _CONFIG_FIELDS if k in kw}
    codec = stage_codec(stage, input_dim, **codec_kw)
    denoiser = DenoiserConfig(kind=core, **kw)
    config = MapDiffusionConfig(
        codec=codec, denoiser=denoiser, min_points=1 if stage == "pl2pl" else 2, **config_kw
    )
    return MapDiffusion(config)


def validate_stage(stage: str, diffusion: object, input_dim: int) -> None:
    """Raise unless ``diffusion`` can refine ``stage``'s rows for an encoder of ``input_dim``.

    Raises:
        TypeError: ``diffusion`` is not a :class:`~mapdiffusion.MapDiffusion`.
        ValueError: its codec does not fit the stage's rows, or pl2pl without ``min_points = 1``.
    """
    if not isinstance(diffusion, MapDiffusion):
        raise TypeError(f"diffusion[{stage!r}] must be a MapDiffusion, got {type(diffusion).__name__}")
    codec = diffusion.codec
    if stage in _DISTANCE_SCALES:
        fits = (codec.input_dim, codec.angle_dims, codec.carry_dims) == (input_dim + 1, (1, 2), ())
        if not fits:
            raise ValueError(
                f"diffusion[{stage!r}] needs a polar codec over input_dim + 1 = {input_dim + 1} "
                f"channels [distance, angle, Δheading{', d_z' if input_dim == 3 else ''}] "
                f"(polar(distance_scale{', extra_scales=(height_scale,)' if input_dim == 3 else ''})),"
                f" got {codec}"
            )
        if stage == "pl2pl" and diffusion.config.min_points != 1:
            raise ValueError(
                "diffusion['pl2pl'] must be built with MapDiffusionConfig(min_points=1): its "
                "elements are single edge descriptors (P = 1)"
            )
        return
    orientation = codec.input_dim == input_dim + 1
    ok = codec.input_dim in (input_dim, input_dim + 1) and not codec.carry_dims
    ok = ok and codec.angle_dims == ((input_dim,) if orientation else ())
    if not ok:
        raise ValueError(
            f"diffusion['cart'] needs a codec over [x, y{', z' if input_dim == 3 else ''}] "
            f"(input_dim {input_dim}) or those plus an orientation angle channel (input_dim "
            f"{input_dim + 1}, angle_dims=({input_dim},)), got {codec}"
        )


SCALE_LIMIT = 2.0
"""A row is far outside its codec's range when a linear channel exceeds this many codec scales."""
_SCALE_KEYWORD = {"pt2pl": "distance_scale", "pl2pl": "distance_scale", "cart": "position_scale"}


def scale_advice(stage: str, codec: FeatureCodec, rows: torch.Tensor, valid: torch.Tensor) -> str | None:
    """A warning when most of a stage's rows lie far outside its codec's range, else ``None``.

    The noise level ``t_trunc`` stands for, and what the docs say a setting means, both assume
    rows of about unit size in the codec's latent; a whole log map in the 60 m × 30 m crop's
    Cartesian scale is not. The advice names the stage and a scale per linear channel: the 90th
    percentile of ``|value|``, rounded up to two significant figures.

    Shapes:
        rows ``(B, N, P, D)`` in the codec's channel order; valid ``(B, N, P)``.
    """
    lin = list(codec.linear_dims)
    if not lin or not bool(valid.any()):
        return None
    values = rows.detach()[valid][:, lin].abs().to(torch.float64)
    scale = torch.tensor(codec.scale, dtype=values.dtype, device=values.device)
    far = float(((values / scale) > SCALE_LIMIT).any(-1).to(torch.float64).mean())
    if far <= 0.5:
        return None
    if len(values) > 100_000:  # a quantile over a large map: a fixed, evenly spaced subset
        values = values[:: len(values) // 100_000 + 1]
    q = torch.quantile(values, 0.9, dim=0).tolist()
    suggested = tuple(float(f"{max(v, 1e-3):.2g}") for v in q)
    return (
        f"{stage}: {far:.0%} of the rows lie more than {SCALE_LIMIT:g}x outside the codec's scale "
        f"{codec.scale}, so its noise levels mean something else than the docs say; "
        f"a scale of about {suggested} (the 90th percentile of |value| per linear channel) puts 90 % "
        f"of them inside [-1, 1]: default_diffusion('{stage}', ..., {_SCALE_KEYWORD[stage]}=...)"
    )
