"""Synthetic ego-centric lane patches for the evaluation tests (no real data needed)."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.data.schema import ElementClass
from mapdiffusion.evaluation import DEFAULT_CROP
from mapdiffusion.geometry import (
    clip_polygon_to_rect,
    clip_polyline_to_rect,
    polyline_length,
    resample_polyline,
)

DIVIDER, BOUNDARY, PED_CROSSING = ElementClass.DIVIDER, ElementClass.BOUNDARY, ElementClass.PED_CROSSING
LANE_OFFSETS = (-5.25, -1.75, 1.75, 5.25)  # dividers (m) from the road reference line
BOUNDARY_OFFSET = 7.0  # road edges (m) from the reference line


def _road_curve(t: np.ndarray, heading: float, curvature: float, lateral: float) -> np.ndarray:
    """Points at arc length ``t`` (m) on a constant-curvature line through ``(0, lateral)``."""
    if abs(curvature) < 1e-9:
        x, y = t * np.cos(heading), t * np.sin(heading)
    else:
        x = (np.sin(heading + curvature * t) - np.sin(heading)) / curvature
        y = -(np.cos(heading + curvature * t) - np.cos(heading)) / curvature
    return np.stack([x, y + lateral], axis=-1)


def _offset_curve(t, heading, curvature, lateral, offset):
    centre = _road_curve(t, heading, curvature, lateral)
    angle = heading + curvature * t
    normal = np.stack([-np.sin(angle), np.cos(angle)], axis=-1)
    return centre + np.asarray(offset)[..., None] * normal


def make_lane_patches(
    num_patches: int, seed: int, *, num_points: int = 20, crop=DEFAULT_CROP, max_elements: int = 12
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random straight and curved roads: 4 dividers, 2 boundaries and sometimes a ped crossing.

    A quarter of the roads are straight. Crossings are closed rings (first point repeated last),
    as :mod:`mapdiffusion.data` stores them. Returns ``points (B, N, P, 2)``, ``mask (B, N)`` and
    ``labels (B, N)`` (:class:`ElementClass` values), each element clipped to ``crop`` (rings as
    polygons) and resampled by arc length.
    """
    rng = np.random.default_rng(seed)
    points = np.zeros((num_patches, max_elements, num_points, 2))
    mask = np.zeros((num_patches, max_elements), dtype=bool)
    labels = np.zeros((num_patches, max_elements), dtype=np.int64)
    t = np.linspace(-45.0, 45.0, 181)
    for b in range(num_patches):
        heading = rng.normal(0.0, np.deg2rad(5.0))
        curvature = 0.0 if rng.random() < 0.25 else rng.uniform(-1 / 80, 1 / 80)
        lateral = rng.uniform(-2.0, 2.0)
        lines = [(DIVIDER, _offset_curve(t, heading, curvature, lateral, o)) for o in LANE_OFFSETS]
        lines += [
            (BOUNDARY, _offset_curve(t, heading, curvature, lateral, s * BOUNDARY_OFFSET)) for s in (-1, 1)
        ]
        if rng.random() < 0.5:
            at = rng.uniform(5.0, 22.0)
            corners_t = np.array([at, at, at + 3.0, at + 3.0, at])
            corners_o = BOUNDARY_OFFSET * np.array([-1.0, 1.0, 1.0, -1.0, -1.0])
            ring = _offset_curve(corners_t, heading, curvature, lateral, corners_o)
            lines.append((PED_CROSSING, ring))
        n = 0
        for label, line in lines:
            if n == max_elements:
                break
            if label == PED_CROSSING:
                piece = clip_polygon_to_rect(line, *crop)
            else:
                pieces = clip_polyline_to_rect(line, *crop)
                piece = max(pieces, key=polyline_length) if pieces else None
            if piece is None or polyline_length(piece) < 2.0:
                continue
            points[b, n] = resample_polyline(piece, num_points)
            mask[b, n], labels[b, n] = True, int(label)
            n += 1
    return points, mask, labels


def make_short_segments(num_patches: int, seed: int, *, num_points: int = 20, length: float = 8.0):
    """Short straight segments at ranges of 2-28 m from the ego, for range-dependence tests.

    Returns ``points (B, 8, P, 2)`` and ``mask (B, 8)`` (all True).
    """
    rng = np.random.default_rng(seed)
    out = np.zeros((num_patches, 8, num_points, 2))
    for b in range(num_patches):
        for i in range(8):
            r = rng.uniform(2.0, 28.0)
            bearing = rng.uniform(0, 2 * np.pi)
            centre = r * np.array([np.cos(bearing), np.sin(bearing)])
            heading = rng.uniform(0, np.pi)
            half = 0.5 * length * np.array([np.cos(heading), np.sin(heading)])
            out[b, i] = centre + np.linspace(-1, 1, num_points)[:, None] * half
    return out, np.ones((num_patches, 8), dtype=bool)


@pytest.fixture(scope="session")
def lane_patches():
    """32 synthetic patches ``(points, mask, labels)``."""
    return make_lane_patches(32, seed=7)


@pytest.fixture(scope="session")
def short_segments():
    """60 patches of 8 short segments ``(points, mask)`` at ranges of 2-28 m."""
    return make_short_segments(60, seed=3)
