"""mapdiffusion.geometry: frames, resampling, clipping, distances, point-in-polygon, joining."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mapdiffusion import geometry as g

# map coordinates at millimetre resolution (no subnormal lengths, which underflow to 0)
coords = st.floats(-50, 50, allow_nan=False, allow_infinity=False).map(lambda v: round(v, 3))
polylines = arrays(np.float64, st.tuples(st.integers(2, 12), st.just(2)), elements=coords)
RECT = ((-10.0, 20.0), (-5.0, 5.0))


def _brute_distance(points, line):
    """Point-to-polyline distance by dense sampling of every segment (slow, obviously right)."""
    t = np.linspace(0, 1, 2001)[:, None]
    dense = np.concatenate([a + t * (b - a) for a, b in zip(line[:-1], line[1:], strict=True)])
    return np.linalg.norm(points[:, None] - dense[None], axis=-1).min(1)


def test_to_local_and_back():
    pts = np.array([[1.0, 2.0], [-3.0, 0.5]])
    local = g.to_local(pts, np.array([1.0, 1.0, 9.0]), np.pi / 2)
    assert np.allclose(local, [[1.0, 0.0], [-0.5, 4.0]])
    assert np.allclose(g.to_global(local, [1.0, 1.0], np.pi / 2), pts)


def test_resample_known_case():
    out = g.resample_polyline(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]), 5)
    assert np.allclose(out, [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]])
    assert np.allclose(g.resample_polyline(np.array([[1.0, 1.0]]), 3), 1.0)
    with pytest.raises(ValueError, match="num_points"):
        g.resample_polyline(np.zeros((2, 2)), 1)


@given(polylines, st.integers(2, 30))
def test_resampled_points_lie_on_the_polyline_and_keep_the_ends(line, n):
    out = g.resample_polyline(line, n)
    assert out.shape == (n, 2)
    assert np.array_equal(out[0], line[0]) and np.array_equal(out[-1], line[-1])
    assert g.distance_to_polylines(out, [line]).max() < 1e-6
    if g.polyline_length(line) > 1e-3:  # equal spacing along the arc
        cum = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
        # arc-length position of each output point, found on the original polyline
        s = np.linspace(0, cum[-1], n)
        expected = np.stack([np.interp(s, cum, line[:, d]) for d in range(2)], -1)
        assert np.allclose(out[1:-1], expected[1:-1], atol=1e-6)


def test_clip_known_cases():
    line = np.array([[-20.0, 0.0], [0.0, 0.0], [0.0, 20.0], [5.0, 20.0], [5.0, 0.0], [30.0, 0.0]])
    pieces = g.clip_polyline_to_rect(line, *RECT)
    assert len(pieces) == 2  # leaves through y = 5, re-enters at x = 5
    assert np.allclose(pieces[0], [[-10, 0], [0, 0], [0, 5]])
    assert np.allclose(pieces[1], [[5, 5], [5, 0], [20, 0]])
    assert g.clip_polyline_to_rect(np.array([[30.0, 30.0], [40.0, 40.0]]), *RECT) == []


@given(polylines)
def test_clipped_pieces_lie_inside_the_rect_and_on_the_line(line):
    (xmin, xmax), (ymin, ymax) = RECT
    pieces = g.clip_polyline_to_rect(line, *RECT)
    for piece in pieces:
        assert piece.ndim == 2 and len(piece) >= 2 and g.polyline_length(piece) > 0
        assert (piece[:, 0] >= xmin - 1e-9).all() and (piece[:, 0] <= xmax + 1e-9).all()
        assert (piece[:, 1] >= ymin - 1e-9).all() and (piece[:, 1] <= ymax + 1e-9).all()
        assert g.distance_to_polylines(piece, [line]).max() < 1e-6
    inside = (line[:, 0] > xmin) & (line[:, 0] < xmax) & (line[:, 1] > ymin) & (line[:, 1] < ymax)
    seg_inside = inside[:-1] & inside[1:] & (np.linalg.norm(np.diff(line, axis=0), axis=1) > 0)
    if seg_inside.any():  # segments wholly inside the rect are kept
        mids = 0.5 * (line[:-1] + line[1:])[seg_inside]
        assert g.distance_to_polylines(mids, pieces).max() < 1e-6


@given(polylines, arrays(np.float64, st.tuples(st.integers(1, 8), st.just(2)), elements=coords))
def test_distance_to_polylines_matches_brute_force(line, points):
    fast = g.distance_to_polylines(points, [line])
    assert np.allclose(fast, _brute_distance(points, line), atol=0.05 + 1e-3 * g.polyline_length(line))
    capped = g.distance_to_polylines(points, [line], max_distance=5.0)
    near = fast <= 5.0
    assert np.allclose(capped[near], fast[near])
    assert (capped[~near] >= 5.0).all()


def test_distance_edge_cases():
    assert np.isinf(g.distance_to_polylines(np.zeros((2, 2)), [])).all()
    assert g.distance_to_polylines(np.array([[3.0, 4.0]]), [np.zeros((1, 2))])[0] == pytest.approx(5)
    with pytest.raises(ValueError, match=r"points must have shape \(M, 2\)"):
        g.distance_to_polylines(np.zeros(3), [np.zeros((2, 2))])


def test_points_in_polygon():
    concave = np.array([[0, 0], [4, 0], [4, 4], [2, 1], [0, 4]], dtype=float)  # a notch on top
    pts = np.array([[1, 1], [2, 3], [3, 0.5], [5, 1], [-1, 2], [2, 0.5]])
    assert g.points_in_polygon(pts, concave).tolist() == [True, False, True, False, False, True]
    closed = np.concatenate([concave, concave[:1]])
    assert g.points_in_polygon(pts, closed).tolist() == g.points_in_polygon(pts, concave).tolist()
    with pytest.raises(ValueError, match="polygon"):
        g.points_in_polygon(pts, concave[:2])


def _area(ring):
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * abs(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))


def test_clip_polygon_to_rect():
    square = np.array([[15.0, -2.0], [25.0, -2.0], [25.0, 2.0], [15.0, 2.0]])
    ring = g.clip_polygon_to_rect(square, *RECT)
    assert np.array_equal(ring[0], ring[-1])
    assert _area(ring) == pytest.approx(5.0 * 4.0)
    assert ring[:, 0].max() == pytest.approx(20.0)
    assert g.clip_polygon_to_rect(square + 100, *RECT) is None
    inside = g.clip_polygon_to_rect(square - [10, 0], *RECT)
    assert _area(inside) == pytest.approx(40.0)


@given(arrays(np.float64, (4, 2), elements=coords))
def test_clipped_polygon_lies_inside(poly):
    ring = g.clip_polygon_to_rect(poly, *RECT)
    if ring is not None:
        (xmin, xmax), (ymin, ymax) = RECT
        assert (ring[:, 0] >= xmin - 1e-9).all() and (ring[:, 0] <= xmax + 1e-9).all()
        assert (ring[:, 1] >= ymin - 1e-9).all() and (ring[:, 1] <= ymax + 1e-9).all()
        assert np.array_equal(ring[0], ring[-1])


def test_join_polylines_forward_backward_and_closing():
    a = np.array([[0.0, 0.0], [1.0, 0.0]])
    b = np.array([[1.0, 0.0], [2.0, 0.0]])
    c = np.array([[3.0, 0.0], [2.0, 0.0]])  # walks backwards
    far = np.array([[10.0, 10.0], [11.0, 10.0]])
    chains = g.join_polylines([b, far, c, a])
    assert sorted(map(len, chains)) == [1, 3]
    joined = g.concatenate_chain([b, far, c, a], max(chains, key=len))
    assert np.allclose(joined[:, 0], [0, 1, 2, 3]) or np.allclose(joined[:, 0], [3, 2, 1, 0])
    ring = [
        np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]),
        np.array([[1.0, 1.0], [0.0, 1.0], [0.0, 0.0]]),
    ]
    (chain,) = g.join_polylines(ring)
    closed = g.concatenate_chain(ring, chain)
    assert len(closed) == 5 and np.allclose(closed[0], closed[-1])
