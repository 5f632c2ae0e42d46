"""Synthetic road patches: smooth multi-lane roads in an ego-centric crop, for tests and demos.

Each scene is a road through the crop — a constant-curvature arc with a random heading and
lateral offset, 2–4 lanes of 3.5 m — giving lane dividers, the two road boundaries, lane
centerlines and sometimes a pedestrian crossing across it. Everything is in metres in the patch
frame (x forward in ``[-30, 30]``, y left in ``[-15, 15]`` by default), clipped to the crop and
resampled to P points by arc length, like the real patches of :mod:`mapdiffusion.data`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapdiffusion.geometry import clip_polyline_to_rect, resample_polyline

DIVIDER, BOUNDARY, PED_CROSSING, CENTERLINE = 0, 1, 2, 3


@dataclass(frozen=True)
class SyntheticBatch:
    """A padded batch of synthetic patches.

    Attributes:
        points: ``(B, N, P, 2)`` float32, metres; padded elements are zero.
        element_mask: ``(B, N)`` bool.
        classes: ``(B, N)`` int64 (0 divider, 1 boundary, 2 ped_crossing, 3 centerline; -1 padding).
    """

    points: np.ndarray
    element_mask: np.ndarray
    classes: np.ndarray


def _arc(offset: float, heading: float, y0: float, curvature: float, length: float = 140.0) -> np.ndarray:
    """Points (m) of a curve parallel (at ``offset`` m to the left) to a constant-curvature centre line."""
    s = np.linspace(-length / 2, length / 2, 141)
    theta = heading + curvature * s
    if abs(curvature) < 1e-6:
        cx, cy = s * np.cos(heading), s * np.sin(heading)
    else:
        cx = (np.sin(theta) - np.sin(heading)) / curvature
        cy = -(np.cos(theta) - np.cos(heading)) / curvature
    nx, ny = -np.sin(theta), np.cos(theta)
    return np.stack([cx + offset * nx, y0 + cy + offset * ny], -1)


def synthetic_scene(rng: np.random.Generator, num_points: int = 20, crop: tuple[float, float] = (30.0, 15.0)):
    """One scene as lists ``(polylines, classes)``; polylines are ``(num_points, 2)`` arrays (m)."""
    hx, hy = crop
    lanes = int(rng.integers(2, 5))
    width = 3.5
    heading = rng.normal(0.0, 0.25)
    y0 = rng.uniform(-4.0, 4.0)
    curvature = rng.normal(0.0, 0.008)
    half = lanes * width / 2
    curves, classes = [], []
    for k in range(lanes + 1):
        off = -half + k * width
        curves.append(_arc(off, heading, y0, curvature))
        classes.append(BOUNDARY if k in (0, lanes) else DIVIDER)
    for k in range(lanes):
        curves.append(_arc(-half + (k + 0.5) * width, heading, y0, curvature))
        classes.append(CENTERLINE)
    if rng.random() < 0.5:  # a crossing across the road, drawn as its closed outline
        x_c = rng.uniform(-hx + 5, hx - 5)
        a = np.array([x_c, y0 - half - 1.0])
        d = np.array([np.sin(-heading), np.cos(heading)]) * (2 * half + 2.0)
        e = np.array([np.cos(heading), np.sin(heading)]) * 4.0
        curves.append(np.stack([a, a + d, a + d + e, a + e, a]))
        classes.append(PED_CROSSING)
    polylines, out_classes = [], []
    for curve, cls in zip(curves, classes):
        for piece in clip_polyline_to_rect(curve, (-hx, hx), (-hy, hy)):
            length = np.linalg.norm(np.diff(piece, axis=0), axis=-1).sum()
            if length >= 2.0:
                polylines.append(resample_polyline(piece, num_points))
                out_classes.append(cls)
    return polylines, out_classes


def synthetic_batch(
    num_scenes: int, num_points: int = 20, crop: tuple[float, float] = (30.0, 15.0), seed: int = 0
) -> SyntheticBatch:
    """``num_scenes`` synthetic patches, padded to the largest element count."""
    rng = np.random.default_rng(seed)
    scenes = [synthetic_scene(rng, num_points, crop) for _ in range(num_scenes)]
    n_max = max((len(p) for p, _ in scenes), default=0)
    points = np.zeros((num_scenes, n_max, num_points, 2), dtype=np.float32)
    mask = np.zeros((num_scenes, n_max), dtype=bool)
    classes = np.full((num_scenes, n_max), -1, dtype=np.int64)
    for i, (polys, cls) in enumerate(scenes):
        for j, (poly, c) in enumerate(zip(polys, cls)):
            points[i, j], mask[i, j], classes[i, j] = poly, True, c
    return SyntheticBatch(points, mask, classes)
