"""Scoring, tables and figures of the map-denoising benchmark."""

from __future__ import annotations

import math

import numpy as np

from mapdiffusion.evaluation.metrics import chamfer_ap, per_point_l2, summarize_errors

ROW_FIELDS = (
    "split",
    "method",
    "start",
    "steps",
    "severity",
    "component",
    "chamfer_m",
    "l2_m",
    "heading_deg",
    "ap",
)


def score(
    pred: np.ndarray, gt, gt_mask, joint, online_mask, online_classes, gt_classes, with_ap=True
) -> dict:
    """Per-element errors on the ground-truth slots, and (``with_ap``) Chamfer mAP over every slot.

    The online map carries no confidences, so every prediction scores 1 (ties keep slot order).
    """
    n = gt.shape[1]
    errors = summarize_errors(pred[:, :n], gt, joint)
    if not with_ap:
        return {
            "chamfer_m": errors["chamfer"],
            "l2_m": errors["l2"],
            "heading_deg": errors["heading_deg"],
            "ap": None,
        }
    ap = chamfer_ap(
        pred,
        online_classes,
        online_mask.astype(np.float64),
        gt,
        gt_classes,
        pred_mask=online_mask,
        gt_mask=gt_mask,
        num_classes=4,
    ).mean_ap
    return {
        "chamfer_m": errors["chamfer"],
        "l2_m": errors["l2"],
        "heading_deg": errors["heading_deg"],
        "ap": ap,
    }


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (average ranks for ties)."""
    from mapdiffusion._optional import require

    stats = require("scipy.stats", "bench")
    if len(a) < 3:
        return float("nan")
    return float(stats.spearmanr(a, b).statistic)


def coverage(spread: np.ndarray, err: np.ndarray) -> tuple[float, float]:
    """Shares of points whose error lies within one and two predicted spreads.

    ``spread`` is an RMS error ``sqrt(E‖e‖²)`` (m), so a calibrated isotropic 2-D Gaussian error
    gives ``1 - e^-1 ≈ 0.63`` and ``1 - e^-4 ≈ 0.98``.
    """
    if len(err) == 0:
        return float("nan"), float("nan")
    return float((err <= spread).mean()), float((err <= 2 * spread).mean())


def oracle_keep(pred: np.ndarray, online: np.ndarray, gt: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """Per element, whichever of the online element and ``pred``'s lies nearer the truth.

    The nearer one has the lower mean point distance. This is the best that a perfect decision
    to keep or refine, on top of ``pred``, could score. It reads the ground truth, so it is a
    diagnostic that bounds what a better choice can gain, never a method. Elements outside
    ``joint``, and slots beyond the ground truth's ``N``, keep ``pred``.

    Shapes:
        pred, online ``(B, N', P, 2)`` with ``N' >= N``; gt ``(B, N, P, 2)``; joint ``(B, N)`` bool
        → like ``pred``.
    """
    if pred.shape != online.shape:
        raise ValueError(f"pred and online must have one shape, got {pred.shape} and {online.shape}")
    n = gt.shape[1]
    if pred.ndim != 4 or pred.shape[1] < n or joint.shape != gt.shape[:2]:
        raise ValueError(
            f"pred must be (B, N' >= {n}, P, 2) and joint {gt.shape[:2]}, got {pred.shape} and {joint.shape}"
        )
    keep = np.zeros(pred.shape[:2], bool)
    # the benchmark's own per-element error (NaN outside joint, where the comparison is False)
    keep[:, :n] = per_point_l2(online[:, :n], gt, joint) < per_point_l2(pred[:, :n], gt, joint)
    return np.where(keep[..., None, None], online, pred)


def _fmt(v, spec=".3f"):
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def format_table(rows: list[dict], split: str = "test") -> str:
    """The main table (severity 1, all components) and the do-no-harm table."""
    rows = [r for r in rows if r["split"] == split and "spearman" not in r]
    main = [r for r in rows if r["severity"] == 1.0 and r["component"] == "all"]
    head = f"{'method':<36}{'start':<15}{'steps':>6}{'L2 m':>8}{'Chamfer m':>11}{'heading°':>10}{'mAP':>7}"
    out = [f"[{split}] severity 1, all components", head, "-" * len(head)]
    for r in main:
        out.append(
            f"{r['method']:<36}{r['start'] or '—':<15}{_fmt(r['steps'], 'd'):>6}{_fmt(r['l2_m']):>8}"
            f"{_fmt(r['chamfer_m']):>11}{_fmt(r['heading_deg'], '.2f'):>10}{_fmt(r['ap']):>7}"
        )
    conditions = []
    for r in rows:
        key = (r["severity"], r["component"])
        if key not in conditions:
            conditions.append(key)
    methods = []
    for r in rows:
        key = (r["method"], r["start"], r["steps"])
        if key not in methods and (r["start"] in (None, "deterministic")) and r["steps"] in (None, 1):
            methods.append(key)
    out += ["", f"[{split}] per-point L2 (m) by condition (deterministic start, 1 step)"]
    names = [f"{s:g}/{c}" for s, c in conditions]
    out.append(f"{'method':<36}" + "".join(f"{n:>15}" for n in names))
    lookup = {(r["method"], r["start"], r["steps"], r["severity"], r["component"]): r for r in rows}
    for m in methods:
        cells = [lookup.get((*m, s, c)) for s, c in conditions]
        out.append(f"{m[0]:<36}" + "".join(f"{_fmt(c['l2_m'] if c else None):>15}" for c in cells))
    return "\n".join(out)
