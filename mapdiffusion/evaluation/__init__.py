"""Evaluation: an online-mapper error simulator, map metrics and classical smoothing baselines.

Everything here is numpy on one patch ``(N, P, 2)`` with an element mask ``(N,)`` or a batch.
"""

from mapdiffusion.evaluation._checks import DEFAULT_CROP, Crop, is_closed
from mapdiffusion.evaluation.baselines import (
    Baseline,
    TuneResult,
    apply_baseline,
    default_grid,
    gaussian_smooth,
    savgol_smooth,
    spline_smooth,
    tune_baseline,
)
from mapdiffusion.evaluation.metrics import (
    DEFAULT_AP_THRESHOLDS,
    ChamferAPResult,
    average_precision,
    chamfer_ap,
    chamfer_distance,
    heading_error,
    masked_mean,
    pairwise_chamfer,
    per_point_l2,
    summarize_errors,
)
from mapdiffusion.evaluation.online_errors import (
    ErrorComponent,
    OnlineErrorConfig,
    OnlineErrorInfo,
    resolve_components,
    simulate_online_map,
)
from mapdiffusion.evaluation.plot import plot_patches

__all__ = [
    "DEFAULT_AP_THRESHOLDS",
    "DEFAULT_CROP",
    "Baseline",
    "ChamferAPResult",
    "Crop",
    "ErrorComponent",
    "OnlineErrorConfig",
    "OnlineErrorInfo",
    "TuneResult",
    "apply_baseline",
    "average_precision",
    "chamfer_ap",
    "chamfer_distance",
    "default_grid",
    "gaussian_smooth",
    "heading_error",
    "is_closed",
    "masked_mean",
    "pairwise_chamfer",
    "per_point_l2",
    "plot_patches",
    "resolve_components",
    "savgol_smooth",
    "simulate_online_map",
    "spline_smooth",
    "summarize_errors",
    "tune_baseline",
]
