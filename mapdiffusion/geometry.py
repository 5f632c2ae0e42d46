"""Planar polyline geometry in numpy: frames, arc-length resampling and clipping to a crop.

All coordinates are metres; headings are radians, counter-clockwise from +x.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles (rad) wrapped into ``[-π, π)``."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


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


def distance_to_polylines(
    points: np.ndarray, polylines: list[np.ndarray], max_distance: float = np.inf
) -> np.ndarray:
    """Distance (m) from each point to the nearest segment of any of ``polylines``.

    Args:
        points: ``(M, 2)`` query points (m).
        polylines: polylines ``(K_i, D)`` (m), only x and y are used; a single point counts as a
            zero-length segment.
        max_distance: distances (m) above this may be returned as ``inf``; a finite value lets
            far segments be skipped, which is much faster on large maps.

    Shapes:
        returns ``(M,)``; ``inf`` everywhere when ``polylines`` is empty.

    Raises:
        ValueError: ``points`` is not ``(M, 2)``.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must have shape (M, 2), got {points.shape}")
    starts, ends = [], []
    for line in polylines:
        line = np.asarray(line, dtype=np.float64)[:, :2]
        if len(line) == 1:
            line = np.repeat(line, 2, axis=0)
        starts.append(line[:-1])
        ends.append(line[1:])
    out = np.full(len(points), np.inf)
    if not starts or not len(points):
        return out
    a, b = np.concatenate(starts), np.concatenate(ends)
    seg_lo, seg_hi = np.minimum(a, b), np.maximum(a, b)
    ab = b - a
    denom = np.maximum((ab**2).sum(-1), 1e-18)
    order = np.argsort(points[:, 0], kind="stable")
    chunk = 256
    for lo in range(0, len(points), chunk):
        idx = order[lo : lo + chunk]
        p = points[idx]
        near = np.ones(len(a), dtype=bool)
        if np.isfinite(max_distance):
            lo, hi = p.min(0) - max_distance, p.max(0) + max_distance
            near = ((seg_lo <= hi) & (seg_hi >= lo)).all(-1)
            if not near.any():
                continue
        sa, sab, sden = a[near], ab[near], denom[near]
        dx = p[:, None, 0] - sa[:, 0]
        dy = p[:, None, 1] - sa[:, 1]
        t = np.clip((dx * sab[:, 0] + dy * sab[:, 1]) / sden, 0.0, 1.0)
        ex, ey = dx - t * sab[:, 0], dy - t * sab[:, 1]
        out[idx] = np.sqrt((ex * ex + ey * ey).min(axis=1))
    return out


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Whether each point lies inside a simple polygon (even-odd rule).

    Args:
        points: ``(M, 2)`` query points (m).
        polygon: ``(K, 2)`` vertices (m), ``K >= 3``; closing the ring (repeating the first vertex)
            is optional.

    Shapes:
        returns ``(M,)`` bool. Points exactly on an edge may fall either way.

    Raises:
        ValueError: ``points`` is not ``(M, 2)`` or ``polygon`` is not ``(K, 2)`` with ``K >= 3``.
    """
    points = np.asarray(points, dtype=np.float64)
    polygon = np.asarray(polygon, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must have shape (M, 2), got {points.shape}")
    if polygon.ndim != 2 or polygon.shape[1] < 2 or len(polygon) < 3:
        raise ValueError(f"polygon must have shape (K, 2) with K >= 3, got {polygon.shape}")
    a = polygon[:, :2]
    b = np.roll(a, -1, axis=0)
    x, y = points[:, None, 0], points[:, None, 1]
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (crosses & (x < x_at)).sum(axis=1) % 2 == 1


def clip_polygon_to_rect(
    polygon: np.ndarray, x_range: tuple[float, float], y_range: tuple[float, float]
) -> np.ndarray | None:
    """Clip a polygon to an axis-aligned rectangle (Sutherland–Hodgman).

    The result is the outline of the intersection, including the stretches that run along the
    rectangle's border, as a closed ring. It is exact for convex polygons (e.g. crossings); a
    concave polygon cut into several parts comes back as one ring joined along the border.

    Args:
        polygon: ``(K, 2)`` vertices (m), ``K >= 3``, closed or not.
        x_range: ``(xmin, xmax)`` of the rectangle (m).
        y_range: ``(ymin, ymax)`` of the rectangle (m).

    Returns:
        ``(K', 2)`` closed ring (first vertex repeated last), or None when nothing is inside.
    """
    ring = np.asarray(polygon, dtype=np.float64)[:, :2]
    if len(ring) > 1 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:-1]
    (xmin, xmax), (ymin, ymax) = x_range, y_range
    planes = ((0, xmin, 1.0), (0, xmax, -1.0), (1, ymin, 1.0), (1, ymax, -1.0))
    verts = list(ring)
    for axis, bound, sign in planes:
        if not verts:
            break
        out = []
        for i, cur in enumerate(verts):
            prev = verts[i - 1]
            cur_in = sign * (cur[axis] - bound) >= 0.0
            prev_in = sign * (prev[axis] - bound) >= 0.0
            if cur_in != prev_in:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                point = prev + t * (cur - prev)
                point[axis] = bound
                out.append(point)
            if cur_in:
                out.append(cur)
        verts = out
    if len(verts) < 3:
        return None
    result = np.asarray(verts)
    return np.concatenate([result, result[:1]])


def join_polylines(polylines: list[np.ndarray], tolerance: float = 0.1) -> list[list[int]]:
    """Group polylines that continue one another end to end (greedy, in input order).

    Two polylines join when an endpoint of one lies within ``tolerance`` of an endpoint of the
    other; a polyline may be walked backwards to join. Joining stops once a chain closes.

    Args:
        polylines: ``(K_i, D)`` polylines (m).
        tolerance: largest endpoint gap (m) that still joins.

    Returns:
        Chains in walking order, each a list of polyline indices where ``~i`` (that is ``-i - 1``)
        means polyline ``i`` walked backwards. :func:`concatenate_chain` builds the points.
    """
    ends = np.array([[line[0][:2], line[-1][:2]] for line in polylines], dtype=np.float64)
    ends = ends.reshape(-1, 2, 2)
    free = np.ones(len(polylines), dtype=bool)
    chains: list[list[int]] = []
    for first in range(len(polylines)):
        if not free[first]:
            continue
        free[first] = False
        chain = [first]
        head, tail = ends[first, 0], ends[first, 1]
        while free.any() and np.linalg.norm(head - tail) > tolerance:
            cand = np.flatnonzero(free)
            gaps = np.linalg.norm(ends[cand] - tail, axis=-1)  # (n, 2): start or end at our tail
            back = np.linalg.norm(ends[cand] - head, axis=-1)  # ... or at our head
            if gaps.min() <= tolerance:
                k, side = np.unravel_index(np.argmin(gaps), gaps.shape)
                j = int(cand[k])
                chain.append(j if side == 0 else ~j)
                tail = ends[j, 1 - side]
            elif back.min() <= tolerance:
                k, side = np.unravel_index(np.argmin(back), back.shape)
                j = int(cand[k])
                chain.insert(0, j if side == 1 else ~j)
                head = ends[j, 0] if side == 1 else ends[j, 1]
            else:
                break
            free[j] = False
        chains.append(chain)
    return chains


def concatenate_chain(polylines: list[np.ndarray], chain: list[int]) -> np.ndarray:
    """The points of a chain from :func:`join_polylines`, shared endpoints kept once.

    Shapes:
        returns ``(K, D)``.
    """
    parts = []
    for n, code in enumerate(chain):
        line = np.asarray(polylines[code] if code >= 0 else polylines[~code][::-1])
        parts.append(line if n == 0 else line[1:])
    return np.concatenate(parts)
