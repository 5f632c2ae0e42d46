"""A seeded simulator of the errors an online HD-map mapper (MapTR, StreamMapNet) makes.

Camera/LiDAR online mappers predict each element with a roughly rigid misplacement that grows with
range (depth and BEV-lifting errors), a small rotation, a smooth low-frequency bend, per-vertex
jitter and wrong endpoints (elements start or stop early or late); they sometimes miss an element
or hallucinate one, and they never predict outside their perception range. The simulator applies
those errors to ground-truth elements, one :class:`ErrorComponent` at a time or all together, with a
single ``severity`` knob: ``0`` is the identity, ``1`` a typical online mapper, ``2`` a bad one.

For a valid ground-truth element ``g`` (``P`` points, ego at the origin, range ``r = ||p||`` in m)
the components are applied in this order:

1. ``TRUNCATION``: each end moves along the element by ``u * severity * truncation_max_fraction``
   of its length, ``u ~ U(-1, 1)``; positive extends the element along its end tangent, negative
   cuts it (each end's cut is capped at 45 % of the length).
2. ``BENDING``: a displacement along the element normal
   ``d(s) = A(r) * sqrt(2 / K) * sum_k a_k sin(2 pi s / lambda_k + phi_k)`` over arc length
   ``s`` (m), with ``K ~ U{1..bending_max_modes}`` modes, ``a_k ~ N(0, 1)``, wavelengths
   ``lambda_k ~ U(bending_wavelength)`` and phases ``phi_k ~ U(0, 2 pi)``, so the RMS displacement
   is ``A(r)``.
3. ``ROTATION``: a rigid rotation by ``theta ~ N(0, sigma_rot(r_e)^2)`` about the element point
   nearest the ego, so the far end of an element moves more than its near end.
4. ``OFFSET``: a rigid translation ``z * sigma_off(r_e)``, ``z ~ N(0, I_2)`` in the ego frame
   (x longitudinal, y lateral).
5. ``JITTER``: independent ``N(0, sigma_jit(r)^2)`` noise on every coordinate of every point.
6. ``DROPOUT``: the element is missed with probability ``min(1, severity * dropout_prob)``.

Every range-dependent magnitude is a pair ``(at_ego, at_range_ref)`` interpolated (and extrapolated)
linearly in range, ``sigma(r) = severity * (a + (b - a) * r / range_ref)``; point-level terms use
each point's range ``r`` and element-level terms the range ``r_e`` of the element's centroid.
``FALSE_POSITIVE`` appends ``min(Poisson(severity * false_positive_rate), max_false_positives)``
ghost elements: copies of random valid ground-truth elements shifted sideways by
``U(false_positive_shift)`` m (or random straight segments when the patch has none), perturbed by
the active geometric components.

Closed rings (crossings from :mod:`mapdiffusion.data`, first point repeated last) stay closed:
they get no truncation, their bending is detrended to close, and their last point follows the
first.

Finally, like a real mapper, every element is kept inside the crop: one that leaves it is clipped
(the longest inside piece of a polyline; a ring is clipped as a polygon) and resampled to ``P``
points equally spaced by arc length, and one pushed entirely out is dropped. Elements inside the
crop keep their perturbed points (resampling is not idempotent: it would move the vertices of a
sharp-cornered ring by decimetres). Index ``i`` of the output is element ``i`` of the ground truth; false-positive
slots are appended after the ``N`` ground-truth slots.

The random draws of each component come from their own generator (seeded in a fixed order from
``rng``), so switching one component on or off does not change the draws of the others.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mapdiffusion.evaluation._checks import (
    DEFAULT_CROP,
    Crop,
    check_crop,
    check_elements,
    check_finite,
    check_mask,
    is_closed,
)
from mapdiffusion.geometry import (
    clip_polygon_to_rect,
    clip_polyline_to_rect,
    polyline_length,
    resample_polyline,
)

_MAX_CUT_FRACTION = 0.45  # each end keeps the element at least 10 % of its length in total


class ErrorComponent(str, enum.Enum):
    """The independent error components of :func:`simulate_online_map`."""

    OFFSET = "offset"
    ROTATION = "rotation"
    BENDING = "bending"
    JITTER = "jitter"
    TRUNCATION = "truncation"
    DROPOUT = "dropout"
    FALSE_POSITIVE = "false_positive"


@dataclass(frozen=True)
class OnlineErrorConfig:
    """Magnitudes of the simulated online-mapper errors.

    The defaults are chosen to resemble a camera-based online mapper (MapTR / StreamMapNet on
    nuScenes or Argoverse 2) at ``severity = 1``: matched elements a few tenths of a metre to about
    a metre off, worse with range. On synthetic lane patches this gives a mean vertex Chamfer
    distance of about 1 m and a Chamfer mAP (0.5 / 1.0 / 1.5 m, perfect classes and scores) of
    about 0.6, the range MapTR-family models report. Every magnitude is multiplied by
    ``severity``; pairs are ``(at the ego, at range_ref)``.

    Per-point L2 is dominated by ``TRUNCATION``: moving an endpoint of a 60 m element by a fraction
    of its length moves it metres, and after arc-length resampling every point shifts along it.

    Attributes:
        severity: overall error level, ``>= 0``; 0 is the identity, 1 typical, 2 bad.
        range_ref: the range (m) at which the second value of each pair applies.
        offset_std: std (m) of the rigid per-element offset along each ego axis.
        rotation_std_deg: std (deg) of the rigid per-element rotation.
        bending_rms: RMS (m) of the smooth normal bending displacement.
        bending_wavelength: ``(min, max)`` wavelength (m) of the bending sinusoids.
        bending_max_modes: the largest number of bending sinusoids per element.
        jitter_std: std (m) of the independent per-point, per-coordinate jitter.
        truncation_max_fraction: the largest endpoint truncation/extension, as a fraction of the
            element length, applied independently at each end.
        dropout_prob: probability that a valid element is missed.
        false_positive_rate: expected number of hallucinated elements per patch (0 = off, which also
            keeps the output at ``N`` elements).
        max_false_positives: number of false-positive slots appended when false positives are on.
        false_positive_shift: ``(min, max)`` sideways shift (m) of a ghost copy from its source.
    """

    severity: float = 1.0
    range_ref: float = 30.0
    offset_std: tuple[float, float] = (0.3, 1.0)
    rotation_std_deg: tuple[float, float] = (1.0, 2.0)
    bending_rms: tuple[float, float] = (0.3, 0.5)
    bending_wavelength: tuple[float, float] = (20.0, 80.0)
    bending_max_modes: int = 3
    jitter_std: tuple[float, float] = (0.05, 0.15)
    truncation_max_fraction: float = 0.15
    dropout_prob: float = 0.02
    false_positive_rate: float = 0.0
    max_false_positives: int = 2
    false_positive_shift: tuple[float, float] = (1.5, 4.0)

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, list):  # JSON round trips turn tuples into lists
                value = tuple(value)
                object.__setattr__(self, field.name, value)
            values = value if isinstance(value, tuple) else (value,)
            if isinstance(value, tuple) and len(value) != 2:
                raise ValueError(f"OnlineErrorConfig.{field.name} must be a pair, got {value!r}")
            if not all(math.isfinite(v) and v >= 0 for v in values):
                raise ValueError(f"OnlineErrorConfig.{field.name} must be finite and >= 0, got {value!r}")
        if self.range_ref <= 0:
            raise ValueError(f"OnlineErrorConfig.range_ref must be > 0 m, got {self.range_ref}")
        if not 0.0 <= self.dropout_prob <= 1.0:
            raise ValueError(f"OnlineErrorConfig.dropout_prob must be in [0, 1], got {self.dropout_prob}")
        if not 0 < self.bending_wavelength[0] <= self.bending_wavelength[1]:
            raise ValueError(
                "OnlineErrorConfig.bending_wavelength must be (min, max) with 0 < min <= max m, "
                f"got {self.bending_wavelength}"
            )
        if self.false_positive_shift[0] > self.false_positive_shift[1]:
            raise ValueError(
                "OnlineErrorConfig.false_positive_shift must be (min, max) with min <= max, "
                f"got {self.false_positive_shift}"
            )
        if int(self.bending_max_modes) != self.bending_max_modes or self.bending_max_modes < 1:
            raise ValueError(
                f"OnlineErrorConfig.bending_max_modes must be an integer >= 1, got {self.bending_max_modes}"
            )
        if int(self.max_false_positives) != self.max_false_positives:
            raise ValueError(
                "OnlineErrorConfig.max_false_positives must be an integer >= 0, "
                f"got {self.max_false_positives}"
            )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of the fields (pairs become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OnlineErrorConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``TypeError``."""
        return cls(**data)


@dataclass(frozen=True)
class OnlineErrorInfo:
    """What :func:`simulate_online_map` did, slot by slot.

    Attributes:
        is_false_positive: ``(..., N + F)`` bool, True for appended false-positive slots that hold
            an element.
        source_index: ``(..., N + F)`` int64, the ground-truth element each slot derives from
            (``i`` for slot ``i < N``; the copied element for a false positive; -1 for none).
        dropped: ``(..., N)`` bool, valid ground-truth elements without a surviving prediction
            (missed by dropout or pushed out of the crop).
        components: the components that were active.
    """

    is_false_positive: np.ndarray
    source_index: np.ndarray
    dropped: np.ndarray
    components: tuple[ErrorComponent, ...]


def resolve_components(
    component: str | ErrorComponent | Iterable[str | ErrorComponent],
) -> tuple[ErrorComponent, ...]:
    """The active components for ``component``: ``"all"``, one component (or its name), or several.

    Raises:
        ValueError: an unknown component name.
    """
    if isinstance(component, str) and not isinstance(component, ErrorComponent):
        if component == "all":
            return tuple(ErrorComponent)
        component = [component]
    elif isinstance(component, ErrorComponent):
        component = [component]
    chosen = set()
    for item in component:
        try:
            chosen.add(ErrorComponent(item))
        except ValueError as error:
            names = ", ".join(c.value for c in ErrorComponent)
            raise ValueError(
                f"component must be 'all' or one of {names} (or a collection of them), got {item!r}"
            ) from error
    return tuple(c for c in ErrorComponent if c in chosen)


def simulate_online_map(
    points: np.ndarray,
    mask: np.ndarray | None,
    config: OnlineErrorConfig | None = None,
    rng: np.random.Generator | int | None = None,
    *,
    component: str | ErrorComponent | Iterable[str | ErrorComponent] = "all",
    crop: Crop = DEFAULT_CROP,
) -> tuple[np.ndarray, np.ndarray, OnlineErrorInfo]:
    """Perturb ground-truth map elements the way an online mapper would predict them.

    Args:
        points: ground-truth elements (m) in the ego frame, ideally inside ``crop``.
        mask: element mask, True = valid; ``None`` means all valid.
        config: error magnitudes; ``None`` uses :class:`OnlineErrorConfig` defaults.
        rng: a numpy Generator or an integer seed (``None`` draws fresh entropy).
        component: ``"all"``, a single :class:`ErrorComponent` (or its name), or a collection.
        crop: ``((xmin, xmax), (ymin, ymax))`` (m) the simulated mapper predicts inside.

    Shapes:
        points: ``(N, P, 2)`` or ``(B, N, P, 2)``; mask: ``(N,)`` or ``(B, N)``.
        returns noisy points ``(..., N + F, P, 2)`` float64 and mask ``(..., N + F)``, where
        ``F = config.max_false_positives`` when false positives are active with a positive rate and
        severity, else ``F = 0``.

    Returns:
        ``(noisy_points, noisy_mask, info)``. Slot ``i < N`` is the prediction of ground-truth
        element ``i``; invalid input slots are copied unchanged; dropped elements and unused
        false-positive slots are zeros with mask False. At ``severity = 0`` the output equals the
        input exactly.

    Raises:
        ValueError: bad shapes, non-finite valid elements, an unknown component or a bad crop.
        TypeError: a non-boolean mask.
    """
    points = check_elements("points", points)
    if points.ndim not in (3, 4):
        raise ValueError(f"points must have shape (N, P, 2) or (B, N, P, 2), got {points.shape}")
    mask = check_mask("mask", mask, points.shape[:-2])
    check_finite("points", points, mask)
    config = OnlineErrorConfig() if config is None else config
    if not isinstance(config, OnlineErrorConfig):
        raise TypeError(f"config must be an OnlineErrorConfig or None, got {type(config).__name__}")
    active = resolve_components(component)
    crop = check_crop(crop)
    generator = np.random.default_rng(rng)
    num_fp = 0
    if ErrorComponent.FALSE_POSITIVE in active and config.false_positive_rate > 0 and config.severity > 0:
        num_fp = int(config.max_false_positives)
    if points.ndim == 3:
        return _simulate_patch(points, mask, config, generator, active, crop, num_fp)
    results = [
        _simulate_patch(p, m, config, generator, active, crop, num_fp)
        for p, m in zip(points, mask, strict=True)
    ]
    if not results:  # B == 0
        n = points.shape[1] + num_fp
        empty = np.zeros((0, n), dtype=bool)
        info = OnlineErrorInfo(empty, np.zeros((0, n), np.int64), np.zeros((0, n - num_fp), bool), active)
        return np.zeros((0, n) + points.shape[2:]), empty.copy(), info
    info = OnlineErrorInfo(
        is_false_positive=np.stack([r[2].is_false_positive for r in results]),
        source_index=np.stack([r[2].source_index for r in results]),
        dropped=np.stack([r[2].dropped for r in results]),
        components=active,
    )
    return np.stack([r[0] for r in results]), np.stack([r[1] for r in results]), info


def _simulate_patch(
    points: np.ndarray,
    mask: np.ndarray,
    config: OnlineErrorConfig,
    rng: np.random.Generator,
    active: tuple[ErrorComponent, ...],
    crop: Crop,
    num_fp: int,
) -> tuple[np.ndarray, np.ndarray, OnlineErrorInfo]:
    n, p, _ = points.shape
    out = np.zeros((n + num_fp, p, 2))
    out[:n] = points
    out_mask = np.zeros(n + num_fp, dtype=bool)
    out_mask[:n] = mask
    source = np.concatenate([np.arange(n), np.full(num_fp, -1)]).astype(np.int64)
    is_fp = np.zeros(n + num_fp, dtype=bool)
    dropped = np.zeros(n, dtype=bool)
    if config.severity == 0:
        return out, out_mask, OnlineErrorInfo(is_fp, source, dropped, active)

    seeds = rng.integers(0, 2**63 - 1, size=len(ErrorComponent))
    gens = {c: np.random.default_rng(int(s)) for c, s in zip(ErrorComponent, seeds, strict=True)}
    draws = _draw_geometric(gens, n, p, config)
    drop_u = gens[ErrorComponent.DROPOUT].random(n)
    drop_prob = min(1.0, config.severity * config.dropout_prob)

    for i in np.flatnonzero(mask):
        result = None
        if not (ErrorComponent.DROPOUT in active and drop_u[i] < drop_prob):
            noisy = _perturb_element(points[i], _select(draws, i), active, config)
            result = _clip_and_resample(noisy, crop, p)
        if result is None:
            out[i], out_mask[i], dropped[i] = 0.0, False, True
        else:
            out[i] = result

    if num_fp:
        fp_gen = gens[ErrorComponent.FALSE_POSITIVE]
        count = min(int(fp_gen.poisson(config.severity * config.false_positive_rate)), num_fp)
        fp_draws = _draw_geometric({c: fp_gen for c in ErrorComponent}, num_fp, p, config)
        valid = np.flatnonzero(mask)
        for k in range(count):
            if len(valid):
                src = int(fp_gen.choice(valid))
                base = _shift_sideways(points[src], fp_gen, config.false_positive_shift)
            else:
                src = -1
                base = _random_segment(fp_gen, crop, p)
            noisy = _perturb_element(base, _select(fp_draws, k), active, config)
            result = _clip_and_resample(noisy, crop, p)
            if result is not None:
                slot = n + k
                out[slot], out_mask[slot], is_fp[slot], source[slot] = result, True, True, src
    return out, out_mask, OnlineErrorInfo(is_fp, source, dropped, active)


def _draw_geometric(
    gens: dict[ErrorComponent, np.random.Generator], n: int, p: int, config: OnlineErrorConfig
) -> dict[str, np.ndarray]:
    """All random numbers the geometric components need for ``n`` elements, per component stream."""
    k = int(config.bending_max_modes)
    bend = gens[ErrorComponent.BENDING]
    num_modes = bend.integers(1, k + 1, size=n)
    amplitudes = bend.standard_normal((n, k)) * (np.arange(k) < num_modes[:, None])
    return {
        "truncation": gens[ErrorComponent.TRUNCATION].uniform(-1.0, 1.0, size=(n, 2)),
        "bend_amplitude": amplitudes * np.sqrt(2.0 / num_modes)[:, None],
        "bend_wavelength": bend.uniform(*config.bending_wavelength, size=(n, k)),
        "bend_phase": bend.uniform(0.0, 2.0 * np.pi, size=(n, k)),
        "rotation": gens[ErrorComponent.ROTATION].standard_normal(n),
        "offset": gens[ErrorComponent.OFFSET].standard_normal((n, 2)),
        "jitter": gens[ErrorComponent.JITTER].standard_normal((n, p, 2)),
    }


def _select(draws: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    return {key: value[i] for key, value in draws.items()}


def _ramp(pair: tuple[float, float], r: np.ndarray | float, config: OnlineErrorConfig) -> np.ndarray:
    """``severity * (a + (b - a) * r / range_ref)``, floored at 0."""
    a, b = pair
    return config.severity * np.maximum(a + (b - a) * np.asarray(r) / config.range_ref, 0.0)


def _perturb_element(
    gt: np.ndarray,
    d: dict[str, np.ndarray],
    active: tuple[ErrorComponent, ...],
    config: OnlineErrorConfig,
) -> np.ndarray:
    """Apply the active geometric components to one ``(P, 2)`` element (rings stay closed)."""
    pts = gt.copy()
    closed = is_closed(gt)
    element_range = float(np.linalg.norm(gt.mean(axis=0)))
    if ErrorComponent.TRUNCATION in active and not closed:
        ends = d["truncation"] * config.severity * config.truncation_max_fraction
        if ends.any():
            pts = _move_ends(pts, *np.maximum(ends, -_MAX_CUT_FRACTION))
    if ErrorComponent.BENDING in active:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=-1))])
        waves = np.sin(2.0 * np.pi * s[:, None] / d["bend_wavelength"] + d["bend_phase"])
        amplitude = _ramp(config.bending_rms, np.linalg.norm(pts, axis=-1), config)
        bend = amplitude * (waves @ d["bend_amplitude"])
        if closed and s[-1] > 0:  # remove the jump at the closing vertex
            bend = bend - (s / s[-1]) * (bend[-1] - bend[0])
        pts = pts + bend[:, None] * _normals(pts)
    if ErrorComponent.ROTATION in active:
        theta = np.deg2rad(_ramp(config.rotation_std_deg, element_range, config)) * d["rotation"]
        pivot = pts[np.argmin(np.linalg.norm(pts, axis=-1))]
        c, s_ = np.cos(theta), np.sin(theta)
        pts = (pts - pivot) @ np.array([[c, s_], [-s_, c]]) + pivot
    if ErrorComponent.OFFSET in active:
        pts = pts + _ramp(config.offset_std, element_range, config) * d["offset"]
    if ErrorComponent.JITTER in active:
        pts = pts + _ramp(config.jitter_std, np.linalg.norm(pts, axis=-1), config)[:, None] * d["jitter"]
    if closed:
        pts[-1] = pts[0]
    return pts


def _normals(pts: np.ndarray) -> np.ndarray:
    """Unit left normals ``(P, 2)`` from central-difference tangents (0 where degenerate)."""
    tangent = np.gradient(pts, axis=0)
    norm = np.linalg.norm(tangent, axis=-1, keepdims=True)
    tangent = np.divide(tangent, norm, out=np.zeros_like(tangent), where=norm > 0)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)


def _move_ends(pts: np.ndarray, start: float, end: float) -> np.ndarray:
    """Extend (positive fraction) or cut (negative) each end by a fraction of the length.

    Returns ``P`` points equally spaced by arc length on the new extent; beyond the original ends
    the element continues along its end tangent.
    """
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
    length = seg.sum()
    if length <= 0.0:
        return pts
    keep = np.concatenate([[True], seg > 0])
    cum = np.concatenate([[0.0], np.cumsum(seg)])[keep]
    base = pts[keep]
    targets = np.linspace(-start * length, length + end * length, len(pts))
    out = np.stack([np.interp(targets, cum, base[:, j]) for j in range(2)], axis=-1)
    head = (base[1] - base[0]) / (cum[1] - cum[0])
    tail = (base[-1] - base[-2]) / (cum[-1] - cum[-2])
    before, after = targets < 0.0, targets > length
    out[before] = base[0] + targets[before, None] * head
    out[after] = base[-1] + (targets[after, None] - length) * tail
    return out


def _clip_and_resample(pts: np.ndarray, crop: Crop, num_points: int) -> np.ndarray | None:
    """``pts`` clipped to ``crop`` and resampled to ``num_points``, or None if nothing is inside.

    An element entirely inside is returned as it is. A closed ring is clipped as a polygon
    (staying closed, running along the border where cut); an open polyline keeps its longest
    inside piece.
    """
    (xmin, xmax), (ymin, ymax) = crop
    x, y = pts[:, 0], pts[:, 1]
    if ((x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)).all():
        return pts
    if is_closed(pts):
        ring = clip_polygon_to_rect(pts, crop[0], crop[1])
        if ring is None or polyline_length(ring) <= 0.0:
            return None
        out = resample_polyline(ring, num_points)
    else:
        pieces = clip_polyline_to_rect(pts, crop[0], crop[1])
        if not pieces:
            return None
        out = resample_polyline(max(pieces, key=polyline_length), num_points)
    out[:, 0] = np.clip(out[:, 0], *crop[0])
    out[:, 1] = np.clip(out[:, 1], *crop[1])
    return out


def _shift_sideways(pts: np.ndarray, rng: np.random.Generator, shift: tuple[float, float]) -> np.ndarray:
    """A ghost copy of ``pts`` moved ``U(shift)`` m along its chord normal, to either side."""
    chord = pts[-1] - pts[0]
    norm = np.linalg.norm(chord)
    direction = np.array([-chord[1], chord[0]]) / norm if norm > 0 else np.array([0.0, 1.0])
    return pts + rng.choice([-1.0, 1.0]) * rng.uniform(*shift) * direction


def _random_segment(rng: np.random.Generator, crop: Crop, num_points: int) -> np.ndarray:
    """A straight segment of 10-30 m with a random centre in ``crop`` and a random heading."""
    centre = np.array([rng.uniform(*crop[0]), rng.uniform(*crop[1])])
    heading = rng.uniform(0.0, 2.0 * np.pi)
    half = 0.5 * rng.uniform(10.0, 30.0) * np.array([np.cos(heading), np.sin(heading)])
    return centre + np.linspace(-1.0, 1.0, num_points)[:, None] * half
