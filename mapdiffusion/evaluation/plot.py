"""Bird's-eye plots of ground-truth, online and refined map elements, one panel per patch.

matplotlib is an optional dependency (extra ``bench``), imported when a plot is drawn; figures are
built with ``matplotlib.figure.Figure`` (no pyplot state, no GUI backend).
"""

from __future__ import annotations

from collections.abc import Sequence
from os import PathLike
from typing import Any

import numpy as np

from mapdiffusion._optional import require
from mapdiffusion.data.schema import ElementClass
from mapdiffusion.evaluation._checks import (
    DEFAULT_CROP,
    Crop,
    check_crop,
    check_elements,
    check_finite,
    check_mask,
)

_CLASS_COLOURS = (
    "tab:orange",
    "tab:blue",
    "tab:green",
    "tab:red",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
)
_UNLABELLED = "tab:gray"
_STYLES = {  # source -> line style
    "ground truth": {"linestyle": "-", "linewidth": 2.2, "alpha": 0.45},
    "online": {"linestyle": "--", "linewidth": 1.1, "alpha": 0.95},
    "refined": {
        "linestyle": "-",
        "linewidth": 1.1,
        "alpha": 0.95,
        "marker": ".",
        "markersize": 2.5,
    },
}


def _class_name(label: int, class_names: Sequence[str] | None) -> str:
    """``class_names[label]``, else the :class:`ElementClass` name, else ``"class <label>"``."""
    if class_names is not None:
        return class_names[label] if label < len(class_names) else f"class {label}"
    try:
        return ElementClass(label).name.lower()
    except ValueError:
        return f"class {label}"


def _batched(name: str, points: object, mask: object | None) -> tuple[np.ndarray, np.ndarray]:
    arr = check_elements(name, points)
    if arr.ndim == 3:
        arr = arr[None]
        mask = None if mask is None else np.asarray(mask)[None]
    if arr.ndim != 4:
        raise ValueError(f"{name} must have shape (N, P, 2) or (B, N, P, 2), got {arr.shape}")
    mask = check_mask(f"{name} mask", mask, arr.shape[:2])
    check_finite(name, arr, mask)
    return arr, mask


def _labels_for(labels: np.ndarray | None, batch: int, num_gt: int, num_slots: int) -> np.ndarray:
    """Per-slot labels ``(B, num_slots)``: the ground-truth labels (0 if none given) for the first
    ``num_gt`` slots, -1 (grey) beyond."""
    out = np.full((batch, num_slots), -1, dtype=np.int64)
    n = min(num_gt, num_slots)
    out[:, :n] = 0 if labels is None else labels[:, :n]
    return out


def plot_patches(
    ground_truth: np.ndarray,
    online: np.ndarray,
    refined: np.ndarray | None = None,
    *,
    gt_mask: np.ndarray | None = None,
    online_mask: np.ndarray | None = None,
    refined_mask: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    class_names: Sequence[str] | None = None,
    crop: Crop = DEFAULT_CROP,
    titles: Sequence[str] | None = None,
    ncols: int = 4,
    panel_size: tuple[float, float] = (2.6, 4.6),
    path: str | PathLike[str] | None = None,
    dpi: int = 150,
) -> Any:
    """Draw ground truth vs online (vs refined) elements, coloured by class, for a grid of patches.

    Each panel shows one patch from above with the ego at the origin, forward (x) up and left (y)
    to the left. Ground truth is a wide pale line, the online map dashed, the refined map solid with
    dots. Slots of ``online``/``refined`` beyond the ``N`` ground-truth slots (false positives) are
    grey.

    Args:
        ground_truth: ground-truth elements (m).
        online: online-mapper elements (m), index-aligned with ``ground_truth`` for ``i < N``.
        refined: refined elements (m), or ``None``.
        gt_mask: ground-truth mask, True = valid; ``None`` means all valid.
        online_mask: online mask; ``None`` means all valid.
        refined_mask: refined mask; ``None`` means all valid.
        labels: integer class of each ground-truth element; ``None`` colours all alike.
        class_names: names for the legend, indexed by label; ``None`` uses :class:`ElementClass`.
        crop: ``((xmin, xmax), (ymin, ymax))`` (m) shown by each panel.
        titles: one title per patch.
        ncols: panels per row.
        panel_size: ``(width, height)`` of one panel in inches.
        path: if given, the figure is saved there as PNG.
        dpi: resolution of the saved PNG.

    Shapes:
        ground_truth: ``(N, P, 2)`` or ``(B, N, P, 2)``; online / refined: ``(..., N_k, P_k, 2)``
        with the same ``B``; masks and labels: the leading ``(B, N_k)`` / ``(B, N)``.

    Returns:
        The ``matplotlib.figure.Figure``.

    Raises:
        ValueError: inconsistent shapes or numbers of patches, ``ncols < 1``, a bad crop.
        ImportError: matplotlib is not installed.
    """
    gt, gt_m = _batched("ground_truth", ground_truth, gt_mask)
    sources = [("ground truth", gt, gt_m), ("online", *_batched("online", online, online_mask))]
    if refined is not None:
        sources.append(("refined", *_batched("refined", refined, refined_mask)))
    num_patches = len(gt)
    for name, arr, _ in sources:
        if len(arr) != num_patches:
            raise ValueError(f"{name} holds {len(arr)} patches but ground_truth holds {num_patches}")
    if labels is not None:
        labels = np.asarray(labels)
        labels = labels[None] if labels.ndim == 1 else labels
        if labels.shape != gt.shape[:2] or not np.issubdtype(labels.dtype, np.integer):
            raise ValueError(
                f"labels must be integers of shape {gt.shape[:2]}, got {labels.dtype} {labels.shape}"
            )
    if titles is not None and len(titles) != num_patches:
        raise ValueError(f"titles must hold {num_patches} strings, got {len(titles)}")
    if ncols < 1:
        raise ValueError(f"ncols must be >= 1, got {ncols}")
    (xmin, xmax), (ymin, ymax) = check_crop(crop)

    figure_module = require("matplotlib.figure", "bench")
    lines = require("matplotlib.lines", "bench")
    ncols = min(ncols, max(num_patches, 1))
    nrows = max(1, -(-num_patches // ncols))
    fig = figure_module.Figure(
        figsize=(panel_size[0] * ncols, panel_size[1] * nrows + 0.4), layout="constrained"
    )
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    for b, ax in enumerate(axes):
        if b >= num_patches:
            ax.set_axis_off()
            continue
        for name, arr, mask in sources:
            slot_labels = _labels_for(labels, num_patches, gt.shape[1], arr.shape[1])[b]
            for i in np.flatnonzero(mask[b]):
                label = slot_labels[i]
                colour = _CLASS_COLOURS[label % len(_CLASS_COLOURS)] if label >= 0 else _UNLABELLED
                ax.plot(arr[b, i, :, 1], arr[b, i, :, 0], color=colour, **_STYLES[name])
        ax.plot([0.0], [0.0], marker="^", color="black", markersize=6)
        ax.set_xlim(ymax, ymin)  # left (+y) on the left
        ax.set_ylim(xmin, xmax)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
        if titles is not None:
            ax.set_title(titles[b], fontsize=8)

    handles = [lines.Line2D([], [], color="black", label=name, **_STYLES[name]) for name, _, _ in sources]
    if labels is not None:
        for c in np.unique(labels[gt_m]) if gt_m.any() else []:
            name = _class_name(int(c), class_names)
            handles.append(lines.Line2D([], [], color=_CLASS_COLOURS[c % len(_CLASS_COLOURS)], label=name))
    fig.legend(
        handles=handles,
        loc="outside lower center",
        ncol=min(len(handles), 6),
        fontsize=7,
        frameon=False,
    )
    if path is not None:
        fig.savefig(path, format="png", dpi=dpi)
    return fig
