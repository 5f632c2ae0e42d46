"""Planar polyline geometry in numpy: frames, arc-length resampling and clipping to a crop.

All coordinates are metres; headings are radians, counter-clockwise from +x.
"""

from __future__ import annotations

import numpy as np


def rotation_matrix(heading: float) -> np.ndarray:
    """The 2x2 matrix that rotates a vector by ``heading`` radians."""
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, -s], [s, c]])


def to_local(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """Express global points in the frame at ``origin`` (m) rotated by ``heading`` (rad).

    Shapes:
        points: ``(..., 2)``; returns the same shape.
    """
    return (np.asarray(points, dtype=np.float64) - np.asarray(origin)[:2]) @ rotation_matrix(heading)


def to_global(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """Inverse of :func:`to_local`."""
    return np.asarray(points, dtype=np.float64) @ rotation_matrix(heading).T + np.asarray(origin)[:2]


def polyline_length(points: np.ndarray) -> float:
    """Total length (m) of a ``(K, D)`` polyline."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points, axis=0), axis=-1).sum())


def resample_polyline(points: np.ndarray, num_points: int) -> np.ndarray:
    """Resample a polyline to ``num_points`` points equally spaced by arc length.

    The first and last points are kept exactly. Repeated points are tolerated; a polyline of zero
    length (or a single point) becomes ``num_points`` copies of its first point.

    Shapes:
        points: ``(K, D)`` with ``K >= 1``; returns ``(num_points, D)``.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or len(points) == 0:
        raise ValueError(f"points must have shape (K, D) with K >= 1, got {points.shape}")
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}")
    seg = np.linalg.norm(np.diff(points, axis=0), axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0.0:
        return np.repeat(points[:1], num_points, axis=0)
    keep = np.concatenate([[True], seg > 0])  # np.interp needs strictly increasing abscissae
    cum, points = cum[keep], points[keep]
    targets = np.linspace(0.0, cum[-1], num_points)
    out = np.stack([np.interp(targets, cum, points[:, d]) for d in range(points.shape[1])], -1)
    out[0], out[-1] = points[0], points[-1]
    return out


def clip_polyline_to_rect(
    points: np.ndarray, x_range: tuple[float, float], y_range: tuple[float, float]
) -> list[np.ndarray]:
    """Clip a 2-D polyline to an axis-aligned rectangle (Liang–Barsky on each segment).

    A polyline that leaves and re-enters the rectangle is split into several pieces; entry and exit
    points on the border are inserted exactly. Pieces of a single point are dropped.

    Args:
        points: ``(K, 2)`` polyline (m).
        x_range: ``(xmin, xmax)`` of the rectangle (m).
        y_range: ``(ymin, ymax)`` of the rectangle (m).

    Returns:
        The pieces inside the rectangle, each ``(K_i, 2)`` with ``K_i >= 2``, in order along the input.
    """
    points = np.asarray(points, dtype=np.float64)
    (xmin, xmax), (ymin, ymax) = x_range, y_range
    pieces: list[list[np.ndarray]] = []
    current: list[np.ndarray] = []
    for a, b in zip(points[:-1], points[1:]):
        d = b - a
        t0, t1 = 0.0, 1.0
        inside = True
        for p, q in ((-d[0], a[0] - xmin), (d[0], xmax - a[0]), (-d[1], a[1] - ymin), (d[1], ymax - a[1])):
            if p == 0.0:
                if q < 0.0:
                    inside = False
                    break
                continue
            r = q / p
            if p < 0.0:
                t0 = max(t0, r)
            else:
                t1 = min(t1, r)
            if t0 > t1:
                inside = False
                break
        if not inside:
            if current:
                pieces.append(current)
                current = []
            continue
        start, end = a + t0 * d, a + t1 * d
        if not current:
            current = [start]
        elif t0 > 0.0:  # re-entered in the same segment after leaving: a new piece
            pieces.append(current)
            current = [start]
        current.append(end)
        if t1 < 1.0:
            pieces.append(current)
            current = []
    if current:
        pieces.append(current)
    out = []
    for piece in pieces:
        arr = np.asarray(piece)
        if len(arr) >= 2 and polyline_length(arr) > 0.0:
            out.append(arr)
    return out
