"""Classical per-element smoothers a practitioner tries before a learned refiner.

Each smoother works element by element along the ordered point axis ``P`` and leaves masked
elements untouched. The output has ``P`` points in the input's order, so it is not resampled by
default; ``resample=True`` respaces each output element equally by arc length. Resampling is not
idempotent (it cuts the corners of a sharp-cornered ring such as a crossing) and on the simulated
online maps it does not lower the per-point L2, hence the default.
:func:`tune_baseline` grid-searches the one smoothing parameter of a smoother to minimise the mean
per-point L2 on a (training) set. scipy is an optional dependency (extra ``bench``), imported when a
smoother runs.

Endpoint handling:

* Gaussian (:func:`gaussian_smooth`): ``endpoints="pin"`` pads each element by point reflection
  about its endpoints (``2 p_0 - p_k``) before ``scipy.ndimage.gaussian_filter1d``, which keeps
  straight lines exactly and the endpoints fixed; ``endpoints="nearest"`` is scipy's
  ``mode='nearest'`` (edge replication), which pulls the endpoints inwards by about
  ``sigma / sqrt(2 pi) = 0.4 * sigma`` point spacings and so shortens every element.
* Savitzky-Golay (:func:`savgol_smooth`): scipy's ``mode='interp'``: the first and last
  ``window_length`` points are replaced by the least-squares polynomial fitted to them, so the
  endpoints are smoothed and polynomials up to ``polyorder`` are kept exactly.
* Smoothing spline (:func:`spline_smooth`): a cubic smoothing spline per coordinate over the
  element's own cumulative arc length (m), with natural end conditions (zero curvature at the
  ends); the endpoints are smoothed and straight lines kept exactly.

Closed rings (crossings from :mod:`mapdiffusion.data`, first point repeated last) have no
endpoints: they are smoothed periodically (``mode='wrap'``; the spline is fitted to five laps and
the middle one kept) and stay closed.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mapdiffusion._optional import require
from mapdiffusion.evaluation._checks import check_elements, check_finite, check_mask, is_closed
from mapdiffusion.evaluation.metrics import masked_mean, per_point_l2
from mapdiffusion.geometry import resample_polyline

_RING_LAPS = 5  # laps a closed ring is repeated for the spline, so its ends do not reach the middle


class Baseline(str, enum.Enum):
    """The classical smoothers, by name."""

    GAUSSIAN = "gaussian"
    SAVGOL = "savgol"
    SPLINE = "spline"


def _prepare(points: object, mask: object | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points = check_elements("points", points)
    mask = check_mask("mask", mask, points.shape[:-2])
    check_finite("points", points, mask)
    return points, mask, points.copy()


def _split_rings(points: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(open, closed)`` masks ``(..., N)`` of the valid polylines and the valid closed rings."""
    flat = points.reshape((-1,) + points.shape[-2:])
    closed = np.array([is_closed(x) for x in flat], dtype=bool).reshape(mask.shape) & mask
    return mask & ~closed, closed


def _close(rings: np.ndarray) -> np.ndarray:
    """Append the first vertex to each ``(M, K, 2)`` ring: ``(M, K + 1, 2)``."""
    return np.concatenate([rings, rings[:, :1]], axis=1)


def _apply(
    points: np.ndarray,
    mask: np.ndarray,
    out: np.ndarray,
    smooth_open: Callable[[np.ndarray], np.ndarray],
    smooth_ring: Callable[[np.ndarray], np.ndarray],
) -> None:
    """Write ``smooth_open`` of the valid polylines ``(M, P, 2)`` and ``smooth_ring`` of the valid
    rings without their repeated vertex ``(M, P - 1, 2)`` (closed again afterwards) into ``out``."""
    opened, closed = _split_rings(points, mask)
    if opened.any():
        out[opened] = smooth_open(points[opened])
    if closed.any():
        out[closed] = _close(smooth_ring(points[closed][:, :-1]))


def _finish(out: np.ndarray, mask: np.ndarray, resample: bool) -> np.ndarray:
    if resample:
        num_points = out.shape[-2]
        flat, flat_mask = out.reshape((-1,) + out.shape[-2:]), mask.reshape(-1)
        for i in np.flatnonzero(flat_mask):
            flat[i] = resample_polyline(flat[i], num_points)
        out = flat.reshape(out.shape)
    return out


def gaussian_smooth(
    points: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    sigma: float = 1.0,
    endpoints: str = "pin",
    truncate: float = 4.0,
    resample: bool = False,
) -> np.ndarray:
    """Gaussian smoothing of each element along its points (``scipy.ndimage.gaussian_filter1d``).

    Args:
        points: map elements (m).
        mask: element mask, True = smooth; masked elements are returned unchanged.
        sigma: kernel standard deviation in points (not metres); 0 skips the filter.
        endpoints: ``"pin"`` (point-reflection padding, see the module docstring) or ``"nearest"``.
        truncate: kernel radius in standard deviations.
        resample: resample each smoothed element to ``P`` points equally spaced by arc length.

    Shapes:
        points: ``(..., N, P, 2)``; mask: ``(..., N)``; returns ``(..., N, P, 2)`` float64.

    Raises:
        ValueError: bad shapes, ``sigma < 0`` or an unknown ``endpoints``.
        ImportError: scipy is not installed.
    """
    points, mask, out = _prepare(points, mask)
    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma must be a finite value >= 0 (points), got {sigma}")
    if endpoints not in ("pin", "nearest"):
        raise ValueError(f"endpoints must be 'pin' or 'nearest', got {endpoints!r}")
    if not mask.any():
        return out
    if sigma > 0:
        ndimage = require("scipy.ndimage", "bench")
        radius = int(truncate * sigma + 0.5)

        def smooth_open(x: np.ndarray) -> np.ndarray:
            if endpoints == "nearest":
                return ndimage.gaussian_filter1d(x, sigma, axis=1, mode="nearest", truncate=truncate)
            padded = np.pad(x, ((0, 0), (radius, radius), (0, 0)), mode="reflect", reflect_type="odd")
            smoothed = ndimage.gaussian_filter1d(padded, sigma, axis=1, mode="nearest", truncate=truncate)
            return smoothed[:, radius : radius + x.shape[1]]

        def smooth_ring(x: np.ndarray) -> np.ndarray:
            return ndimage.gaussian_filter1d(x, sigma, axis=1, mode="wrap", truncate=truncate)

        _apply(points, mask, out, smooth_open, smooth_ring)
    return _finish(out, mask, resample)


def savgol_smooth(
    points: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    window_length: int = 7,
    polyorder: int = 2,
    resample: bool = False,
) -> np.ndarray:
    """Savitzky-Golay smoothing of each element along its points (``scipy.signal.savgol_filter``).

    Args:
        points: map elements (m).
        mask: element mask, True = smooth; masked elements are returned unchanged.
        window_length: odd window in points, ``polyorder < window_length <= P``; ``polyorder + 1``
            (or ``+ 2`` to make it odd) is the identity.
        polyorder: degree of the local polynomial (2 or 3 are usual).
        resample: resample each smoothed element to ``P`` points equally spaced by arc length.

    Shapes:
        points: ``(..., N, P, 2)``; mask: ``(..., N)``; returns ``(..., N, P, 2)`` float64.

    Raises:
        ValueError: bad shapes, or a window that is even, not above ``polyorder`` or above ``P``.
        ImportError: scipy is not installed.
    """
    points, mask, out = _prepare(points, mask)
    num_points = points.shape[-2]
    if int(polyorder) != polyorder or polyorder < 0:
        raise ValueError(f"polyorder must be an integer >= 0, got {polyorder}")
    if (
        int(window_length) != window_length
        or window_length % 2 == 0
        or not polyorder < window_length <= num_points
    ):
        raise ValueError(
            f"window_length must be an odd integer with polyorder={polyorder} < window_length <= "
            f"P={num_points}, got {window_length}"
        )
    if not mask.any():
        return out
    signal = require("scipy.signal", "bench")
    window, order = int(window_length), int(polyorder)
    _apply(
        points,
        mask,
        out,
        lambda x: signal.savgol_filter(x, window, order, axis=1, mode="interp"),
        lambda x: signal.savgol_filter(x, window, order, axis=1, mode="wrap"),
    )
    return _finish(out, mask, resample)


def spline_smooth(
    points: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    lam: float | None = None,
    resample: bool = False,
) -> np.ndarray:
    """Cubic smoothing spline of each element over its arc length (``make_smoothing_spline``).

    Minimises ``sum_i ||p_i - f(s_i)||^2 + lam * integral ||f''(s)||^2 ds`` per element, with
    ``s_i`` the cumulative arc length (m) of the input polyline.

    Args:
        points: map elements (m).
        mask: element mask, True = smooth; masked elements are returned unchanged.
        lam: regularisation weight (m^3); larger is smoother, 0 interpolates; ``None`` picks it per
            element by generalised cross-validation.
        resample: resample each smoothed element to ``P`` points equally spaced by arc length.

    Shapes:
        points: ``(..., N, P, 2)``; mask: ``(..., N)``; returns ``(..., N, P, 2)`` float64.
        Elements with fewer than 5 distinct consecutive points are returned unchanged.

    Raises:
        ValueError: bad shapes or ``lam < 0``.
        ImportError: scipy is not installed.
    """
    points, mask, out = _prepare(points, mask)
    if lam is not None and not (np.isfinite(lam) and lam >= 0):
        raise ValueError(f"lam must be a finite value >= 0 (m^3) or None, got {lam}")
    if not mask.any():
        return out
    interpolate = require("scipy.interpolate", "bench")
    flat, flat_mask = out.reshape((-1,) + out.shape[-2:]), mask.reshape(-1)
    for i in np.flatnonzero(flat_mask):
        element = flat[i]
        closed = is_closed(element)
        if closed:  # _RING_LAPS laps of the ring, smoothed, keep the middle one
            element = np.concatenate([element[:-1]] * _RING_LAPS + [element[:1]])
        seg = np.linalg.norm(np.diff(element, axis=0), axis=-1)
        keep = np.concatenate([[True], seg > 1e-9])
        if keep.sum() < 5:
            continue
        s = np.concatenate([[0.0], np.cumsum(seg)])
        spline = interpolate.make_smoothing_spline(s[keep], element[keep], lam=lam)
        if closed:
            lap, middle = len(flat[i]) - 1, _RING_LAPS // 2
            flat[i] = _close(spline(s[middle * lap : (middle + 1) * lap])[None])[0]
        else:
            flat[i] = spline(s)
    return _finish(flat.reshape(out.shape), mask, resample)


_PARAMETER: dict[Baseline, tuple[str, Callable[..., np.ndarray]]] = {
    Baseline.GAUSSIAN: ("sigma", gaussian_smooth),
    Baseline.SAVGOL: ("window_length", savgol_smooth),
    Baseline.SPLINE: ("lam", spline_smooth),
}


def default_grid(baseline: Baseline | str, num_points: int, polyorder: int = 2) -> tuple[float, ...]:
    """The parameter grid :func:`tune_baseline` searches by default; each includes the identity.

    Gaussian: ``sigma`` in points from 0 to 4; Savitzky-Golay: every odd window from the identity to
    the largest odd ``<= P``; spline: ``lam`` (m^3) from 0 to ``1e5`` on a log scale.
    """
    baseline = Baseline(baseline)
    if baseline is Baseline.GAUSSIAN:
        return (0.0, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0)
    if baseline is Baseline.SAVGOL:
        start = polyorder + 1 if (polyorder + 1) % 2 else polyorder + 2
        return tuple(float(w) for w in range(start, num_points + 1, 2))
    return (0.0,) + tuple(float(x) for x in np.logspace(-2, 5, 15))


def apply_baseline(
    baseline: Baseline | str,
    points: np.ndarray,
    mask: np.ndarray | None,
    value: float,
    **kwargs: Any,
) -> np.ndarray:
    """Run ``baseline`` with its smoothing parameter set to ``value``.

    Args:
        baseline: a :class:`Baseline` or its name.
        points: map elements (m), ``(..., N, P, 2)``.
        mask: element mask ``(..., N)``, True = smooth.
        value: sigma (points), window_length (points) or lam (m^3).
        **kwargs: other keyword arguments of the smoother (e.g. ``polyorder``, ``endpoints``).

    Raises:
        ValueError: an unknown baseline name, or what the smoother raises.
    """
    try:
        baseline = Baseline(baseline)
    except ValueError as error:
        names = ", ".join(b.value for b in Baseline)
        raise ValueError(f"baseline must be one of {names}, got {baseline!r}") from error
    name, function = _PARAMETER[baseline]
    if baseline is Baseline.SAVGOL:
        value = int(value)
    return function(points, mask, **{name: value}, **kwargs)


@dataclass(frozen=True)
class TuneResult:
    """The outcome of :func:`tune_baseline`.

    Attributes:
        baseline: the smoother tuned.
        parameter: the name of its smoothing parameter.
        best_value: the grid value with the lowest mean per-point L2 (first one on ties).
        values: the grid searched.
        errors: mean per-point L2 (m) for each grid value.
    """

    baseline: Baseline
    parameter: str
    best_value: float
    values: tuple[float, ...]
    errors: tuple[float, ...]


def tune_baseline(
    baseline: Baseline | str,
    noisy: np.ndarray,
    target: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    grid: Sequence[float] | None = None,
    **kwargs: Any,
) -> TuneResult:
    """Grid-search a smoother's parameter to minimise mean per-point L2 to ``target``.

    Call it on the training split only and apply ``best_value`` to the test split.

    Args:
        baseline: a :class:`Baseline` or its name.
        noisy: online (noisy) elements (m).
        target: ground-truth elements (m), index-aligned with ``noisy``.
        mask: elements to smooth and score, True = valid in both (e.g. ``gt_mask & online_mask``).
        grid: values to try; ``None`` uses :func:`default_grid`.
        **kwargs: fixed keyword arguments of the smoother.

    Shapes:
        noisy, target: ``(..., N, P, 2)``; mask: ``(..., N)``.

    Returns:
        A :class:`TuneResult`.

    Raises:
        ValueError: mismatched shapes, an empty grid or no valid element.
    """
    noisy = check_elements("noisy", noisy)
    target = check_elements("target", target)
    if noisy.shape != target.shape:
        raise ValueError(f"noisy and target must have the same shape, got {noisy.shape} and {target.shape}")
    mask = check_mask("mask", mask, noisy.shape[:-2])
    check_finite("noisy", noisy, mask)
    check_finite("target", target, mask)
    if not mask.any():
        raise ValueError("mask must select at least one element to tune on")
    baseline = Baseline(baseline)
    if grid is None:
        grid = default_grid(baseline, noisy.shape[-2], int(kwargs.get("polyorder", 2)))
    values = tuple(float(v) for v in grid)
    if not values:
        raise ValueError("grid must hold at least one value")
    errors = tuple(
        masked_mean(per_point_l2(apply_baseline(baseline, noisy, mask, v, **kwargs), target, mask), mask)
        for v in values
    )
    best = int(np.argmin(errors))
    return TuneResult(baseline, _PARAMETER[baseline][0], values[best], values, errors)
