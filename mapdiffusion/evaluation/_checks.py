"""Input checks shared by the evaluation modules (element arrays, masks, crops) and ring detection."""

from __future__ import annotations

import numpy as np

from mapdiffusion.geometry import polyline_length

Crop = tuple[tuple[float, float], tuple[float, float]]
"""An axis-aligned ego-centric crop ``((xmin, xmax), (ymin, ymax))`` in metres."""

DEFAULT_CROP: Crop = ((-30.0, 30.0), (-15.0, 15.0))
"""The online-mapping crop: 30 m behind to 30 m ahead (x), 15 m right to 15 m left (y)."""


def check_elements(name: str, points: object, *, min_points: int = 2) -> np.ndarray:
    """Return ``points`` as a float64 array of shape ``(..., N, P, 2)``.

    Args:
        name: the argument name used in error messages.
        points: array-like of map elements (m).
        min_points: the smallest accepted ``P``.

    Raises:
        ValueError: the array has fewer than 3 dimensions, a last axis other than 2 or fewer than
            ``min_points`` points per element.
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim < 3 or arr.shape[-1] != 2 or arr.shape[-2] < min_points:
        raise ValueError(
            f"{name} must have shape (N, P, 2) or (B, N, P, 2) with P >= {min_points}, got {arr.shape}"
        )
    return arr


def check_finite(name: str, points: np.ndarray, mask: np.ndarray) -> None:
    """Raise ``ValueError`` if a valid element of ``points`` holds NaN or inf.

    Padded (masked) elements may hold anything, NaN included.

    Shapes:
        points: ``(..., N, P, 2)``; mask: ``(..., N)``.
    """
    bad = ~np.isfinite(points).all(axis=(-1, -2)) & mask
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name} must be finite where the mask is True; element {index} is not")


def check_mask(name: str, mask: object | None, lead_shape: tuple[int, ...]) -> np.ndarray:
    """Return a boolean element mask of shape ``lead_shape`` (``(N,)`` or ``(B, N)``).

    ``None`` means every element is valid.

    Raises:
        TypeError: the mask is not boolean.
        ValueError: the mask shape differs from ``lead_shape``.
    """
    if mask is None:
        return np.ones(lead_shape, dtype=bool)
    arr = np.asarray(mask)
    if arr.dtype != np.bool_:
        raise TypeError(f"{name} must be a boolean array (True = valid), got dtype {arr.dtype}")
    if arr.shape != tuple(lead_shape):
        raise ValueError(f"{name} must have shape {tuple(lead_shape)}, got {arr.shape}")
    return arr


def check_crop(crop: object) -> Crop:
    """Return ``crop`` as ``((xmin, xmax), (ymin, ymax))`` floats.

    Raises:
        ValueError: the crop is not two increasing ``(min, max)`` pairs.
    """
    try:
        (xmin, xmax), (ymin, ymax) = crop  # type: ignore[misc]
        out = ((float(xmin), float(xmax)), (float(ymin), float(ymax)))
    except (TypeError, ValueError) as error:
        raise ValueError(f"crop must be ((xmin, xmax), (ymin, ymax)) in m, got {crop!r}") from error
    if not (out[0][0] < out[0][1] and out[1][0] < out[1][1]):
        raise ValueError(f"crop must have xmin < xmax and ymin < ymax, got {crop!r}")
    return out


def is_closed(points: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether a ``(P, 2)`` element is a closed ring (first point repeated last, within ``tol`` m).

    Crossings come as closed rings from :mod:`mapdiffusion.data`; the simulator and the smoothing
    baselines keep them closed.
    """
    return (
        len(points) > 3
        and float(np.abs(points[0] - points[-1]).max()) <= tol
        and (polyline_length(points) > 0.0)
    )
