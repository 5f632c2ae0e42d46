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

**Codec scales** (the metres a linear channel maps to 1) come, in :func:`default_diffusion`, from
the first source that has one:

=========  ==========================  =========================  =====================  ==========
stage      keyword                     ``data=`` (:func:`fit_     ``encoder=`` (the      fallback
                                       scales`)                   host)
=========  ==========================  =========================  =====================  ==========
pt2pl      ``distance_scale``,         90th percentile of |row|   ``pt2pl_radius`` when  20 m, 2 m
           ``height_scale``            per linear channel         the host has one
pl2pl      same                        same, on the merged edges  ``pl2pl_radius``       50 m, 2 m
cart       ``position_scale``          same: the scene extent     none                   (30, 15, 2)
                                       about the scene's mean
=========  ==========================  =========================  =====================  ==========

QCNet's map encoder has no pt2pl radius (a point belongs to its polygon) and no extent; the data
give those. The fallbacks are the 60 m x 30 m ego crop's; a refiner whose scale puts most rows far
outside it warns at its first refinement (:func:`scale_advice`).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn
from torch_geometric.data import HeteroData

from mapdiffusion.codecs import FeatureCodec, polar
from mapdiffusion.config import MapDiffusionConfig
from mapdiffusion.denoisers import DenoiserConfig
from mapdiffusion.diffusion import MapDiffusion

from .qcnet_relations import (
    PL2PL_MAX_NUM_NEIGHBORS,
    cart_relation,
    pl2pl_relation,
    polar_order,
    pt2pl_relation,
)

#: The stages, in the order they act on the map.
STAGES = ("cart", "pt2pl", "pl2pl")

_CONFIG_FIELDS = ("schedule", "t_trunc", "prediction", "loss_reduction", "smoothing")
_CODEC_FIELDS = ("distance_scale", "height_scale", "position_scale", "orientation")
_DISTANCE_SCALES = {"pt2pl": 20.0, "pl2pl": 50.0}

#: The refiner each stage gets unless told otherwise (keywords of
#: :class:`~mapdiffusion.denoisers.DenoiserConfig`; a ``core=`` or size keyword replaces its entry).
#: Sized by cost on whole Argoverse 2 log maps at upstream's hyperparameters, where one refine
#: step must stay a small share of the host's encoder (``benchmarks/qcnet_cost.py``, which also
#: trains these against the Transformer at hidden 64, depth 2, the defaults before, on the map and
#: the prediction benchmark). pt2pl and cart: the 1-D U-Net, linear in the points where point
#: attention is quadratic, and it skips the padding of short polygons (QCNet's maps pad every
#: polygon to the longest); 4 heads in its element context, as the map benchmark's refiners.
#: pl2pl's rows are sets of single vectors with no ordered axis: the Transformer, as narrow, with
#: one head across each set, read through 8 inducing tokens (``set_inducing``: ``2·N·8`` instead of
#: the ``N²`` of a set of up to 250 edges, where the full attention was a third of its cost; pass
#: ``set_inducing=0`` for the full attention).
DEFAULT_DENOISERS: dict[str, dict[str, object]] = {
    "pt2pl": {"kind": "unet1d", "hidden_dim": 16, "depth": 1, "num_heads": 4},
    "cart": {"kind": "unet1d", "hidden_dim": 16, "depth": 1, "num_heads": 4},
    "pl2pl": {"kind": "transformer", "hidden_dim": 16, "depth": 1, "num_heads": 1, "set_inducing": 8},
}

CART_SMOOTHING = 1.0
"""``MapDiffusionConfig.smoothing`` of the default cart refiner: the ``λ`` (m³) of its learned
smoothing step, the strength the map benchmark tunes for the smoothing spline on its training
maps. The step starts closed, so a fresh cart refiner is still the identity; training opens it
(on the place-held-out validation it takes the small U-Net's heading error on a correct map from
5.3° to about 2°, docs/benchmarks.md). Pass ``smoothing=0`` to build none."""

TRAINING_DEFAULTS: dict[str, dict[str, float]] = {
    "pt2pl": {"tangent_weight": 0.0, "deterministic_fraction": 0.5},
    "cart": {"tangent_weight": 1.0, "deterministic_fraction": 0.75},
    "pl2pl": {"tangent_weight": 0.0, "deterministic_fraction": 0.5},
}
"""How :meth:`~mapdiffusion.adapters.qcnet.QCNetMapDiffusion.diffusion_loss` trains each stage by
default: ``MapDiffusion.loss``'s tangent term, and the share of graphs trained at the deterministic
start (step ``t_trunc``, no noise) that refinement begins from. The cart pair was chosen on the
map benchmark's place-held-out validation (``benchmarks/map_place_validation.py``,
docs/benchmarks.md): with the tangent term, 0.75 beats 0 (the paper's objective) and 0.5 on every
L2, Chamfer and heading cell, and at 0.95 and above the refiner no longer removes per-point
jitter. Without the term 0.75 is worse than 0.5, and neither is validated on the polar
descriptors, so pt2pl and pl2pl keep the library's 0.5 and no term."""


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
        distance_scale: metres mapped to 1 for the descriptor distance (None: the fallback of
            the module's table; :func:`default_diffusion` takes it from the host or the data).
        height_scale: metres mapped to 1 for ``d_z`` or ``z`` (``input_dim = 3`` only).
        position_scale: cart: metres mapped to 1 per coordinate (None: the fallback,
            ``(30, 15[, height_scale])``, the 60 m x 30 m crop; :func:`fit_scales` fits the
            scene's extent).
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


def host_scales(encoder: nn.Module) -> dict[str, dict[str, float]]:
    """The codec scales a host encoder fixes, per stage (keywords of :func:`stage_codec`).

    pl2pl: ``distance_scale = pl2pl_radius`` (m): no radius edge is longer, and the lane topology
    joins neighbouring polygons, so the rows lie in about ``[0, 1]``. pt2pl: ``distance_scale =
    pt2pl_radius`` (m) when the host has one (QCNet's map encoder has not). cart: nothing.
    """
    out: dict[str, dict[str, float]] = {s: {} for s in STAGES}
    for stage, attribute in (("pl2pl", "pl2pl_radius"), ("pt2pl", "pt2pl_radius")):
        radius = getattr(encoder, attribute, None)
        if radius is not None and float(radius) > 0:
            out[stage]["distance_scale"] = float(radius)
    return out


def _round_scale(value: float) -> float:
    """A scale (m) to two significant figures, at least 1 mm."""
    return float(f"{max(float(value), 1e-3):.2g}")


def _linear_quantiles(codec: FeatureCodec, rows: torch.Tensor, quantile: float) -> list[float]:
    """The ``quantile`` of ``|value|`` per linear channel of ``rows`` (codec order), rounded.

    Shapes:
        rows: ``(E, codec.input_dim)``.
    """
    values = rows.detach()[:, list(codec.linear_dims)].abs().to(torch.float64)
    if len(values) > 100_000:  # a quantile over a large map: a fixed, evenly spaced subset
        values = values[:: len(values) // 100_000 + 1]
    return [_round_scale(v) for v in torch.quantile(values, quantile, dim=0).tolist()]


def fit_scales(
    data: HeteroData,
    encoder: nn.Module,
    stages: Iterable[str] = STAGES,
    *,
    quantile: float = 0.9,
) -> dict[str, dict[str, object]]:
    """Codec scales fitted on a batch: per linear channel, the ``quantile`` of ``|row|``.

    The rows are the online rows each stage refines, built as the wrapped ``encoder`` builds them
    (its ``input_dim``, ``pl2pl_radius`` and neighbour cap): pt2pl and pl2pl ``[|d_xy|, d_z]``,
    cart ``[x, y, z]`` about each scene's mean point (the scene's extent). With the default
    quantile, 90 % of the rows' linear channels lie inside ``[-1, 1]`` of the codec's latent.
    Fit on a representative batch (a few scenes of the training set) and pass the result, or
    ``data=``, to :func:`default_diffusion`.

    Args:
        data: a map graph (a ``torch_geometric`` ``Batch`` of scenes).
        encoder: the host's ``QCNetMapEncoder`` (``input_dim``, ``pl2pl_radius``).
        stages: the stages to fit.
        quantile: in ``(0, 1]``.

    Returns:
        ``{stage: keywords of default_diffusion}``: ``distance_scale`` (and, for
        ``input_dim = 3``, ``height_scale``) for pt2pl and pl2pl, ``position_scale`` ``(sx, sy[,
        sz])`` for cart, in metres to two significant figures; an empty dict for a stage without
        rows.

    Raises:
        ValueError: an unknown stage, or ``quantile`` outside ``(0, 1]``.
    """
    stages = (stages,) if isinstance(stages, str) else tuple(stages)
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise ValueError(f"stages must be names from {STAGES}, got {stages}")
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must lie in (0, 1], got {quantile!r}")
    input_dim = int(encoder.input_dim)
    out: dict[str, dict[str, object]] = {}
    for stage in stages:
        if stage == "pt2pl":
            rows = pt2pl_relation(data, input_dim, 1).rows[:, polar_order(input_dim)]
        elif stage == "pl2pl":
            cap = int(getattr(encoder, "pl2pl_max_num_neighbors", PL2PL_MAX_NUM_NEIGHBORS))
            relation = pl2pl_relation(data, input_dim, float(encoder.pl2pl_radius), cap)
            rows = relation.rows[:, polar_order(input_dim)]
        else:
            rows = cart_relation(data, input_dim, False, 1).rows
        if rows.size(0) == 0:
            out[stage] = {}
            continue
        scales = _linear_quantiles(stage_codec(stage, input_dim, orientation=False), rows, quantile)
        if stage == "cart":
            out[stage] = {"position_scale": tuple(scales)}
        else:
            out[stage] = {"distance_scale": scales[0]}
            if input_dim == 3:
                out[stage]["height_scale"] = scales[1]
    return out


def default_diffusion(
    stage: str,
    input_dim: int | None = None,
    core: str | None = None,
    *,
    encoder: nn.Module | None = None,
    data: HeteroData | None = None,
    **kw: object,
) -> MapDiffusion:
    """A freshly built refiner for one stage (so the wrapped encoder is unchanged until trained).

    The codec's scales come from ``kw``, else the fit on ``data`` (:func:`fit_scales`), else the
    host ``encoder`` (:func:`host_scales`), else the fallbacks (the module's table).

    Args:
        stage: ``"pt2pl"``, ``"pl2pl"`` or ``"cart"``.
        input_dim: the encoder's ``input_dim`` (2 or 3); None takes ``encoder.input_dim``.
        core: ``"transformer"`` or ``"unet1d"`` (pt2pl and cart only: pl2pl rows are sets of
            single vectors, with no ordered axis to convolve along); None: the stage's entry of
            :data:`DEFAULT_DENOISERS`.
        encoder: the host's ``QCNetMapEncoder``: ``input_dim`` and the scales it fixes
            (``pl2pl_radius``).
        data: a representative batch to fit the scales on (needs ``encoder``).
        **kw: codec options of :func:`stage_codec` (``distance_scale``, ``height_scale``,
            ``position_scale``, ``orientation``); :class:`~mapdiffusion.MapDiffusionConfig`
            fields (``t_trunc``, ``prediction``, ``loss_reduction``, ``schedule``, ``smoothing``:
            cart's default is :data:`CART_SMOOTHING`); the rest go
            to :class:`~mapdiffusion.denoisers.DenoiserConfig` (``hidden_dim``, ``depth``, ...),
            over the stage's :data:`DEFAULT_DENOISERS`.

    Returns:
        The :class:`~mapdiffusion.MapDiffusion`; pl2pl's has ``min_points = 1``.

    Raises:
        ValueError: an unknown stage or core, pl2pl with ``core="unet1d"``, neither
            ``input_dim`` nor ``encoder``, an ``input_dim`` other than the encoder's, or ``data``
            without ``encoder``.
        TypeError: an unknown keyword.
    """
    if stage == "pl2pl" and core not in (None, "transformer"):
        raise ValueError(
            f"pl2pl refines unordered sets of edge descriptors (P = 1); use core='transformer', got {core!r}"
        )
    if stage not in STAGES:
        raise ValueError(f"stage must be 'pt2pl', 'pl2pl' or 'cart', got {stage!r}")
    if encoder is not None:
        if input_dim is not None and int(input_dim) != int(encoder.input_dim):
            raise ValueError(
                f"input_dim={input_dim} differs from the encoder's input_dim={encoder.input_dim}"
            )
        input_dim = int(encoder.input_dim)
    if input_dim is None:
        raise ValueError("default_diffusion needs input_dim or encoder= (the host's QCNetMapEncoder)")
    if data is not None and encoder is None:
        raise ValueError(
            "data= fits the scales on the rows the host builds from it; pass encoder= (the host's "
            "QCNetMapEncoder) too"
        )
    codec_kw: dict[str, object] = {}
    if encoder is not None:
        codec_kw.update(host_scales(encoder)[stage])
    if data is not None:
        codec_kw.update(fit_scales(data, encoder, (stage,))[stage])
    codec_kw.update({k: kw.pop(k) for k in _CODEC_FIELDS if k in kw})
    config_kw = {"smoothing": CART_SMOOTHING if stage == "cart" else 0.0}
    config_kw.update({k: kw.pop(k) for k in _CONFIG_FIELDS if k in kw})
    codec = stage_codec(stage, input_dim, **codec_kw)
    denoiser_kw = {**DEFAULT_DENOISERS[stage], **kw}
    if core is not None:
        denoiser_kw["kind"] = core
    denoiser = DenoiserConfig(**denoiser_kw)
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


def scale_advice(
    stage: str, codec: FeatureCodec, rows: torch.Tensor, valid: torch.Tensor | None = None
) -> str | None:
    """A warning when most of a stage's rows lie far outside its codec's range, else ``None``.

    The noise level ``t_trunc`` stands for, and what the docs say a setting means, both assume
    rows of about unit size in the codec's latent; a whole log map in the 60 m × 30 m crop's
    Cartesian scale is not. The advice names the stage and a scale per linear channel: the 90th
    percentile of ``|value|`` to two significant figures, as :func:`fit_scales` fits it.

    Shapes:
        rows ``(B, N, P, D)`` in the codec's channel order; valid ``(B, N, P)`` (None: every row).
    """
    lin = list(codec.linear_dims)
    flat = rows.detach().reshape(-1, rows.size(-1)) if valid is None else rows.detach()[valid]
    if not lin or len(flat) == 0:
        return None
    values = flat[:, lin].abs().to(torch.float64)
    scale = torch.tensor(codec.scale, dtype=values.dtype, device=values.device)
    far = float(((values / scale) > SCALE_LIMIT).any(-1).to(torch.float64).mean())
    if far <= 0.5:
        return None
    suggested = tuple(_linear_quantiles(codec, flat, 0.9))
    return (
        f"{stage}: {far:.0%} of the rows lie more than {SCALE_LIMIT:g}x outside the codec's scale "
        f"{codec.scale}, so its noise levels mean something else than the docs say; "
        f"a scale of about {suggested} (the 90th percentile of |value| per linear channel) puts 90 % "
        f"of them inside [-1, 1]: default_diffusion('{stage}', ..., {_SCALE_KEYWORD[stage]}=...), or "
        f"default_diffusion('{stage}', encoder=encoder, data=batch) to fit it (fit_scales)"
    )
