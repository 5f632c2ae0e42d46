"""Map metrics: per-element errors of matched elements and MapTR-style Chamfer AP.

Per-element errors compare element ``i`` of a prediction with element ``i`` of the ground truth
(the one-to-one correspondence a refiner keeps); they return ``NaN`` for masked elements, and
:func:`masked_mean` / :func:`summarize_errors` reduce them. Pass the joint mask
``gt_mask & pred_mask`` so that only elements present in both are scored.

Definitions, for polylines ``a = (a_1..a_P)`` and ``b = (b_1..b_Q)`` (points in m):

* per-point L2 (m, needs ``P = Q``): ``(1/P) sum_i ||a_i - b_i||``;
* symmetric Chamfer distance (m): ``CD(a, b) = (d(a, b) + d(b, a)) / 2`` with the directed mean
  nearest-vertex distance ``d(a, b) = (1/P) sum_i min_j ||a_i - b_j||``. It compares vertex sets, so
  it depends on the sampling; MapTR resamples both polylines to 100 points by arc length first,
  which ``num_sample`` reproduces. With ``P = Q`` and no resampling, ``CD <= L2``;
* segment heading error (deg, in ``[0, 180]``): the mean over segments ``k`` of
  ``|wrap(angle(b_{k+1} - b_k) - angle(a_{k+1} - a_k))|`` with ``wrap`` onto ``[-180, 180]``;
  polylines are ordered, so a reversed element has a 180 deg error. Segments of zero length in
  either polyline are skipped (an element with none left scores ``NaN``).

Chamfer AP follows MapTR's evaluation (``hustvl/MapTR``, ``map_utils/mean_ap.py`` and ``tpfp.py``):
for each class and threshold, in each patch the predictions are visited by descending score; each
is assigned to the ground-truth element with the smallest Chamfer distance; it is a true positive
if that distance is ``<= threshold`` and that ground truth is not already taken, else a false
positive (it does not fall back to its second-nearest ground truth). Over the whole set the
predictions are sorted by descending score (stable sort, ties keep input order), giving
``recall = TP / num_gt`` and ``precision = TP / (TP + FP)``, and AP is the area under the
interpolated precision-recall curve (:func:`average_precision`). A class without ground truth has
an undefined (``NaN``) AP and is left out of the mean; a class with ground truth and no
predictions has AP 0. mAP is the mean over classes of the mean AP over thresholds (the same as
MapTR's mean over thresholds of the per-threshold mAP). MapTR scores only pairs whose 2 m buffers
intersect (minimum distance <= 4 m) and gives the others a distance of 100 m; since the Chamfer
distance is never below the minimum distance, that changes no match for thresholds up to 4 m and is
not reproduced here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mapdiffusion.evaluation._checks import check_elements, check_finite, check_mask
from mapdiffusion.geometry import resample_polyline

DEFAULT_AP_THRESHOLDS: tuple[float, ...] = (0.5, 1.0, 1.5)
"""MapTR's Chamfer thresholds (m)."""


def _pair(
    pred: object, target: object, mask: object | None, *, same_points: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pred = check_elements("pred", pred)
    target = check_elements("target", target)
    if same_points and pred.shape != target.shape:
        raise ValueError(
            f"pred and target must have the same shape (..., N, P, 2), got {pred.shape} and {target.shape}"
        )
    if pred.shape[:-2] != target.shape[:-2]:
        raise ValueError(
            f"pred and target must have the same leading shape (..., N), got {pred.shape} and {target.shape}"
        )
    mask = check_mask("mask", mask, pred.shape[:-2])
    check_finite("pred", pred, mask)
    check_finite("target", target, mask)
    return pred, target, mask


def per_point_l2(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Mean Euclidean distance (m) between corresponding points of corresponding elements.

    Args:
        pred: predicted elements (m).
        target: ground-truth elements (m).
        mask: element mask, True = scored; ``None`` scores all.

    Shapes:
        pred, target: ``(..., N, P, 2)``; mask: ``(..., N)``; returns ``(..., N)``.

    Returns:
        Per-element L2 (m), ``NaN`` where masked.

    Raises:
        ValueError: mismatched shapes or non-finite valid elements.
        TypeError: a non-boolean mask.
    """
    pred, target, mask = _pair(pred, target, mask, same_points=True)
    dist = np.linalg.norm(pred - target, axis=-1).mean(axis=-1)
    return np.where(mask, dist, np.nan)


def _directed_chamfer(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d(a, b), d(b, a))`` for ``a (..., P, 2)``, ``b (..., Q, 2)`` (lead dims broadcast)."""
    dx = a[..., :, None, 0] - b[..., None, :, 0]
    dy = a[..., :, None, 1] - b[..., None, :, 1]
    sq = dx * dx + dy * dy  # sqrt is monotonic: take it after the minimum
    return np.sqrt(sq.min(axis=-1)).mean(axis=-1), np.sqrt(sq.min(axis=-2)).mean(axis=-1)


def _resample_all(points: np.ndarray, num_sample: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Resample each valid element of ``(..., N, P, 2)`` to ``num_sample`` points; masked -> 0."""
    flat = points.reshape((-1,) + points.shape[-2:])
    keep = np.ones(len(flat), dtype=bool) if mask is None else mask.reshape(-1)
    out = np.zeros((len(flat), num_sample, points.shape[-1]))
    for i in np.flatnonzero(keep):
        out[i] = resample_polyline(flat[i], num_sample)
    return out.reshape(points.shape[:-2] + (num_sample, points.shape[-1]))


def chamfer_distance(
    pred: np.ndarray,
    target: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    num_sample: int | None = None,
) -> np.ndarray:
    """Symmetric Chamfer distance (m) between corresponding elements (see the module docstring).

    Args:
        pred: predicted elements (m).
        target: ground-truth elements (m).
        mask: element mask, True = scored; ``None`` scores all.
        num_sample: if given, resample both polylines to this many points by arc length first
            (MapTR uses 100); ``None`` compares the vertices as given.

    Shapes:
        pred: ``(..., N, P, 2)``; target: ``(..., N, Q, 2)``; mask: ``(..., N)``; returns
        ``(..., N)``.

    Returns:
        Per-element Chamfer distance (m), ``NaN`` where masked.

    Raises:
        ValueError: mismatched leading shapes, non-finite valid elements or ``num_sample < 2``.
        TypeError: a non-boolean mask.
    """
    pred, target, mask = _pair(pred, target, mask, same_points=False)
    if num_sample is not None:
        if num_sample < 2:
            raise ValueError(f"num_sample must be >= 2 or None, got {num_sample}")
        pred = _resample_all(pred, num_sample, mask)
        target = _resample_all(target, num_sample, mask)
    ab, ba = _directed_chamfer(pred, target)
    return np.where(mask, 0.5 * (ab + ba), np.nan)


def pairwise_chamfer(pred: np.ndarray, target: np.ndarray, max_distance: float | None = None) -> np.ndarray:
    """Symmetric Chamfer distance (m) between every predicted and every ground-truth element.

    Args:
        pred: predicted elements (m).
        target: ground-truth elements (m).
        max_distance: if given, pairs whose bounding boxes are farther apart than this (m) are
            not computed and get ``inf``. Exact as a filter: every point of one element is at
            least the box gap from every point of the other, so such a pair's Chamfer distance
            exceeds ``max_distance`` anyway.

    Shapes:
        pred: ``(N, P, 2)``; target: ``(M, Q, 2)``; returns ``(N, M)``.

    Raises:
        ValueError: inputs that are not ``(K, P, 2)`` arrays of finite points.
    """
    pred = np.asarray(pred, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    for name, arr in (("pred", pred), ("target", target)):
        if arr.ndim != 3 or arr.shape[-1] != 2 or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be a finite array of shape (K, P, 2), got {arr.shape}")
    out = np.full((len(pred), len(target)), np.inf)
    if max_distance is None:
        candidates = np.ones_like(out, dtype=bool)
    else:
        lo_p, hi_p = pred.min(axis=1), pred.max(axis=1)
        lo_t, hi_t = target.min(axis=1), target.max(axis=1)
        gap = np.maximum(lo_t[None] - hi_p[:, None], lo_p[:, None] - hi_t[None]).clip(min=0)  # (N, M, 2)
        candidates = np.linalg.norm(gap, axis=-1) <= max_distance
    for i, element in enumerate(pred):  # one row at a time keeps memory at M * P * Q
        cols = np.flatnonzero(candidates[i])
        if len(cols):
            ab, ba = _directed_chamfer(element[None], target[cols])
            out[i, cols] = 0.5 * (ab + ba)
    return out


def heading_error(
    pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None, *, eps: float = 1e-9
) -> np.ndarray:
    """Mean absolute heading difference (deg, in ``[0, 180]``) between corresponding segments.

    Args:
        pred: predicted elements (m).
        target: ground-truth elements (m).
        mask: element mask, True = scored; ``None`` scores all.
        eps: segments shorter than this (m) in either polyline are skipped.

    Shapes:
        pred, target: ``(..., N, P, 2)``; mask: ``(..., N)``; returns ``(..., N)``.

    Returns:
        Per-element heading error (deg), ``NaN`` where masked or where no segment is scored.

    Raises:
        ValueError: mismatched shapes or non-finite valid elements.
        TypeError: a non-boolean mask.
    """
    pred, target, mask = _pair(pred, target, mask, same_points=True)
    a, b = np.diff(pred, axis=-2), np.diff(target, axis=-2)
    cross = b[..., 0] * a[..., 1] - b[..., 1] * a[..., 0]
    dot = (a * b).sum(axis=-1)
    angle = np.abs(np.degrees(np.arctan2(cross, dot)))  # signed difference is already in [-180, 180]
    valid = (np.linalg.norm(a, axis=-1) > eps) & (np.linalg.norm(b, axis=-1) > eps)
    count = valid.sum(axis=-1)
    total = np.where(valid, angle, 0.0).sum(axis=-1)
    mean = np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)
    return np.where(mask, mean, np.nan)


def masked_mean(values: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean of ``values`` over ``mask`` (and over non-NaN entries); ``NaN`` when nothing is left.

    Shapes:
        values and mask: the same shape, e.g. ``(N,)`` or ``(B, N)``.

    Raises:
        ValueError: mismatched shapes.
        TypeError: a non-boolean mask.
    """
    values = np.asarray(values, dtype=np.float64)
    mask = check_mask("mask", mask, values.shape) & ~np.isnan(values)
    return float(values[mask].mean()) if mask.any() else float("nan")


def summarize_errors(
    pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None
) -> dict[str, float]:
    """Mean per-point L2 (m), Chamfer distance (m, vertices as given) and heading error (deg).

    Shapes:
        pred, target: ``(..., N, P, 2)``; mask: ``(..., N)``.

    Returns:
        ``{"l2": m, "chamfer": m, "heading_deg": deg, "num_elements": count}``; the means are
        ``NaN`` when no element is scored.
    """
    pred, target, mask = _pair(pred, target, mask, same_points=True)
    return {
        "l2": masked_mean(per_point_l2(pred, target, mask), mask),
        "chamfer": masked_mean(chamfer_distance(pred, target, mask), mask),
        "heading_deg": masked_mean(heading_error(pred, target, mask), mask),
        "num_elements": float(mask.sum()),
    }


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """Area under the interpolated precision-recall curve (VOC 2010+ / mmdet ``mode='area'``).

    The curve is padded to recall ``0`` and ``1`` with precision ``0``, precision is replaced by its
    running maximum from the right (the interpolated precision ``p(r) = max_{r' >= r} p(r')``), and
    AP is the sum of ``(r_{k+1} - r_k) * p(r_{k+1})`` over the points where recall changes; every
    point of the curve is used (not the 11- or 101-point sampling).

    Shapes:
        recall, precision: ``(K,)``, in order of descending score; ``K = 0`` gives 0.

    Raises:
        ValueError: mismatched shapes.
    """
    recall = np.asarray(recall, dtype=np.float64)
    precision = np.asarray(precision, dtype=np.float64)
    if recall.ndim != 1 or recall.shape != precision.shape:
        raise ValueError(
            f"recall and precision must both have shape (K,), got {recall.shape} and {precision.shape}"
        )
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


@dataclass(frozen=True)
class ChamferAPResult:
    """Chamfer AP per threshold and class.

    Attributes:
        thresholds: the Chamfer thresholds (m).
        ap: ``(T, C)`` AP per threshold and class, ``NaN`` for classes without ground truth.
        num_gt: ``(C,)`` ground-truth elements per class.
        num_pred: ``(C,)`` predicted elements per class.
    """

    thresholds: tuple[float, ...]
    ap: np.ndarray
    num_gt: np.ndarray
    num_pred: np.ndarray

    @property
    def class_ap(self) -> np.ndarray:
        """``(C,)`` AP of each class averaged over thresholds (``NaN`` without ground truth)."""
        return self.ap.mean(axis=0)

    @property
    def mean_ap(self) -> float:
        """mAP: mean of :attr:`class_ap` over classes with ground truth (``NaN`` if none)."""
        scored = self.num_gt > 0
        return float(self.class_ap[scored].mean()) if scored.any() else float("nan")


def _as_patches(name: str, value: object, trailing: int) -> list[np.ndarray]:
    """A batch as a list of per-patch arrays with ``trailing`` dims after ``N``.

    A list whose items each have ``trailing + 1`` dims is a list of patches; anything else is
    converted to an array, which holds one patch (``trailing + 1`` dims) or a batch (one more).
    """
    if (
        isinstance(value, Sequence)
        and len(value) > 0
        and all(np.ndim(item) == trailing + 1 for item in value)
    ):
        return [np.asarray(item) for item in value]
    arr = np.asarray(value)
    if arr.ndim == trailing + 1:
        return [arr]
    if arr.ndim == trailing + 2:
        return list(arr)
    raise ValueError(
        f"{name} must be one patch with {trailing + 1} dims, a batch with {trailing + 2} "
        f"dims or a list of patches, got shape {arr.shape}"
    )


def chamfer_ap(
    pred_points: np.ndarray | Sequence[np.ndarray],
    pred_labels: np.ndarray | Sequence[np.ndarray],
    pred_scores: np.ndarray | Sequence[np.ndarray],
    gt_points: np.ndarray | Sequence[np.ndarray],
    gt_labels: np.ndarray | Sequence[np.ndarray],
    *,
    pred_mask: np.ndarray | Sequence[np.ndarray] | None = None,
    gt_mask: np.ndarray | Sequence[np.ndarray] | None = None,
    num_classes: int | None = None,
    thresholds: Sequence[float] = DEFAULT_AP_THRESHOLDS,
    num_sample: int | None = 100,
) -> ChamferAPResult:
    """MapTR-style Chamfer AP over a set of patches (see the module docstring for the protocol).

    Args:
        pred_points: predicted elements (m) of each patch.
        pred_labels: integer class of each prediction, in ``[0, num_classes)``.
        pred_scores: confidence of each prediction (higher = more confident).
        gt_points: ground-truth elements (m) of each patch.
        gt_labels: integer class of each ground-truth element.
        pred_mask: prediction mask, True = valid; ``None`` means all valid.
        gt_mask: ground-truth mask, True = valid; ``None`` means all valid.
        num_classes: number of classes; ``None`` uses the largest label + 1.
        thresholds: Chamfer thresholds (m); a match needs ``CD <= threshold``.
        num_sample: resample every polyline to this many points by arc length before the Chamfer
            distance (MapTR: 100); ``None`` uses the vertices as given.

    Shapes:
        One patch: points ``(N, P, 2)``, labels/scores/mask ``(N,)``; a batch: ``(B, N, P, 2)`` and
        ``(B, N)``, or lists of per-patch arrays (``N`` may differ per patch).

    Returns:
        A :class:`ChamferAPResult`; ``result.mean_ap`` is the mAP.

    Raises:
        ValueError: inconsistent shapes or numbers of patches, labels out of range, bad thresholds.
    """
    preds = _as_patches("pred_points", pred_points, 2)
    gts = _as_patches("gt_points", gt_points, 2)
    plabels = _as_patches("pred_labels", pred_labels, 0)
    pscores = _as_patches("pred_scores", pred_scores, 0)
    glabels = _as_patches("gt_labels", gt_labels, 0)
    pmasks = [None] * len(preds) if pred_mask is None else _as_patches("pred_mask", pred_mask, 0)
    gmasks = [None] * len(gts) if gt_mask is None else _as_patches("gt_mask", gt_mask, 0)
    lengths = {len(x) for x in (preds, gts, plabels, pscores, glabels, pmasks, gmasks)}
    if len(lengths) != 1:
        raise ValueError(
            "pred_points, pred_labels, pred_scores, gt_points, gt_labels and the masks must "
            "hold the same number of patches, got "
            f"{[len(x) for x in (preds, plabels, pscores, gts, glabels, pmasks, gmasks)]}"
        )
    thresholds = tuple(float(t) for t in thresholds)
    if not thresholds or any(not np.isfinite(t) or t < 0 for t in thresholds):
        raise ValueError(f"thresholds must be a non-empty list of finite values >= 0 m, got {thresholds}")
    if num_sample is not None and num_sample < 2:
        raise ValueError(f"num_sample must be >= 2 or None, got {num_sample}")

    patches = []
    for b in range(len(preds)):
        patches.append(
            (
                *_patch_elements("pred", preds[b], plabels[b], pmasks[b], b, pscores[b]),
                *_patch_elements("gt", gts[b], glabels[b], gmasks[b], b, None)[:2],
            )
        )
    all_labels = np.concatenate([np.concatenate([p[1], p[4]]) for p in patches] or [np.zeros(0)])
    if num_classes is None:
        num_classes = int(all_labels.max()) + 1 if all_labels.size else 0
    if all_labels.size and (all_labels.min() < 0 or all_labels.max() >= num_classes):
        raise ValueError(
            f"labels must lie in [0, num_classes={num_classes}), got range "
            f"[{int(all_labels.min())}, {int(all_labels.max())}]"
        )

    ap = np.full((len(thresholds), num_classes), np.nan)
    num_gt = np.zeros(num_classes, dtype=np.int64)
    num_pred = np.zeros(num_classes, dtype=np.int64)
    for c in range(num_classes):
        scores, dists, gt_counts = [], [], []
        for ppts, plab, pscore, gpts, glab in patches:
            p_sel, g_sel = plab == c, glab == c
            p, s, g = ppts[p_sel], pscore[p_sel], gpts[g_sel]
            if num_sample is not None:
                p, g = _resample_all(p, num_sample), _resample_all(g, num_sample)
            scores.append(s)
            far = max(thresholds)  # pairs farther apart than every threshold can never match
            dists.append(pairwise_chamfer(p, g, max_distance=far) if len(g) else np.zeros((len(p), 0)))
            gt_counts.append(len(g))
        num_gt[c], num_pred[c] = sum(gt_counts), sum(len(s) for s in scores)
        if num_gt[c] == 0:
            continue
        for t, threshold in enumerate(thresholds):
            tp = np.concatenate(
                [_greedy_tp(d, s, threshold) for d, s in zip(dists, scores, strict=True)] or [np.zeros(0)]
            )
            order = np.argsort(-np.concatenate(scores or [np.zeros(0)]), kind="stable")
            tp_cum = np.cumsum(tp[order])
            fp_cum = np.cumsum(1.0 - tp[order])
            recall = tp_cum / num_gt[c]
            precision = tp_cum / np.maximum(tp_cum + fp_cum, np.finfo(np.float64).eps)
            ap[t, c] = average_precision(recall, precision)
    return ChamferAPResult(thresholds=thresholds, ap=ap, num_gt=num_gt, num_pred=num_pred)


def _patch_elements(
    kind: str, points: np.ndarray, labels: np.ndarray, mask: np.ndarray | None, b: int, scores
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate one patch and keep its valid elements: ``(points, labels, scores)``."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[-1] != 2 or points.shape[1] < 2:
        raise ValueError(f"{kind}_points[{b}] must have shape (N, P, 2) with P >= 2, got {points.shape}")
    n = len(points)
    labels = np.asarray(labels)
    if labels.shape != (n,) or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(
            f"{kind}_labels[{b}] must be an integer array of shape ({n},), got {labels.dtype} {labels.shape}"
        )
    mask = check_mask(f"{kind}_mask[{b}]", mask, (n,))
    check_finite(f"{kind}_points[{b}]", points, mask)
    if scores is None:
        scores = np.zeros(n)
    scores = np.asarray(scores, dtype=np.float64)
    if scores.shape != (n,) or not np.all(np.isfinite(scores[mask])):
        raise ValueError(f"{kind}_scores[{b}] must be a finite array of shape ({n},), got {scores.shape}")
    return points[mask], labels[mask].astype(np.int64), scores[mask]


def _greedy_tp(dist: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """MapTR's per-patch matching: ``(N,)`` 1.0 for true positives, 0.0 for false positives.

    ``dist`` is the ``(N, M)`` Chamfer matrix of one patch and class.
    """
    tp = np.zeros(len(scores))
    if dist.shape[1] == 0:
        return tp
    nearest = dist.argmin(axis=1)
    nearest_dist = dist[np.arange(len(scores)), nearest]
    taken = np.zeros(dist.shape[1], dtype=bool)
    for i in np.argsort(-scores, kind="stable"):
        if nearest_dist[i] <= threshold and not taken[nearest[i]]:
            taken[nearest[i]] = True
            tp[i] = 1.0
    return tp
