"""Pair an online map with its ground truth, element for element and point for point.

The diffusion loss needs the online map and its target matched: elements by Hungarian matching on
Chamfer distance within each class (as MapTR and StreamMapNet match in their own training), then
each matched ground-truth element resampled to the online element's point count by arc length and
oriented like it (an open polyline may be reversed; a closed ring may also start anywhere).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapdiffusion._optional import require
from mapdiffusion.evaluation._checks import is_closed
from mapdiffusion.evaluation.metrics import pairwise_chamfer
from mapdiffusion.geometry import resample_polyline


@dataclass(frozen=True)
class Matching:
    """Which ground-truth element each online element matched (-1: none, a false positive) and
    the ground-truth elements no online element matched (missed).

    Shapes:
        online_to_gt ``(N,)`` int64; distance ``(N,)`` float64 Chamfer (m), inf where unmatched.
    """

    online_to_gt: np.ndarray
    distance: np.ndarray
    missed: np.ndarray

    @property
    def num_false_positives(self) -> int:
        return int((self.online_to_gt < 0).sum())

    @property
    def num_missed(self) -> int:
        return len(self.missed)


def match_elements(
    online: list[np.ndarray],
    online_classes: np.ndarray,
    gt: list[np.ndarray],
    gt_classes: np.ndarray,
    max_distance: float = 5.0,
    num_sample: int = 50,
) -> Matching:
    """Hungarian matching of online to ground-truth elements of the same class on Chamfer
    distance (both resampled to ``num_sample`` points); pairs farther than ``max_distance`` (m)
    stay unmatched.

    Args:
        online, gt: lists of ``(P_i, 2)`` polylines (m).
        online_classes, gt_classes: ``(N,)`` and ``(M,)`` class ids; only equal classes match.

    Raises:
        ValueError: lengths disagree or ``max_distance`` is not positive.
    """
    if len(online) != len(online_classes) or len(gt) != len(gt_classes):
        raise ValueError(
            f"online ({len(online)}) and gt ({len(gt)}) need one class each, got "
            f"{len(online_classes)} and {len(gt_classes)}"
        )
    if not max_distance > 0:
        raise ValueError(f"max_distance must be > 0 (m), got {max_distance}")
    n, m = len(online), len(gt)
    online_to_gt = np.full(n, -1, np.int64)
    distance = np.full(n, np.inf)
    if n and m:
        a = np.stack([resample_polyline(e, num_sample) for e in online])
        b = np.stack([resample_polyline(e, num_sample) for e in gt])
        cost = pairwise_chamfer(a, b, max_distance=max_distance)
        cost[np.asarray(online_classes)[:, None] != np.asarray(gt_classes)[None]] = np.inf
        feasible = np.isfinite(cost) & (cost <= max_distance)
        big = max_distance * (n + m + 1) + 1.0  # an infeasible pair never beats leaving both unmatched
        rows, cols = require("scipy.optimize", "train").linear_sum_assignment(np.where(feasible, cost, big))
        ok = feasible[rows, cols]
        online_to_gt[rows[ok]] = cols[ok]
        distance[rows[ok]] = cost[rows[ok], cols[ok]]
    missed = np.setdiff1d(np.arange(m), online_to_gt[online_to_gt >= 0])
    return Matching(online_to_gt, distance, missed)


def align_target(online: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``gt`` resampled to ``online``'s point count and oriented like it: the direction (and, for
    a closed ring, the start point) with the least mean point distance to ``online``.

    Shapes:
        online ``(P, 2)``, gt ``(Q, 2)`` → ``(P, 2)`` float64.
    """
    p = len(online)
    online = np.asarray(online, np.float64)
    if is_closed(np.asarray(gt, np.float64)) and is_closed(online):
        ring = resample_polyline(gt, p)[:-1]  # p - 1 distinct points, first repeated last
        options = []
        for seq in (ring, ring[::-1]):
            for shift in range(p - 1):
                r = np.roll(seq, -shift, axis=0)
                options.append(np.concatenate([r, r[:1]]))
    else:
        fwd = resample_polyline(gt, p)
        options = [fwd, fwd[::-1]]
    cost = [np.linalg.norm(o - online, axis=-1).mean() for o in options]
    return np.ascontiguousarray(options[int(np.argmin(cost))])
