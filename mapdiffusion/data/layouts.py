"""Converters between patch arrays and the prediction layouts of MapTR and StreamMapNet.

Both hosts predict a set of vectors with a label and a score each: ``vectors (N, P, 2)``,
``labels (N,)``, ``scores (N,)`` (MapTR names them ``pts_3d``, ``labels_3d``, ``scores_3d``;
both key sets are read). Their label ids differ:

============  ========  ============  ========
class         MapTR     StreamMapNet  here
============  ========  ============  ========
divider       0         1             DIVIDER
ped_crossing  1         0             PED_CROSSING
boundary      2         2             BOUNDARY
============  ========  ============  ========

Neither has a centerline id, so converting patches that hold CENTERLINE elements must say what
to do: :attr:`CenterlinePolicy.RAISE` (the default) refuses, :attr:`CenterlinePolicy.DROP`
leaves them out and reports how many in :attr:`LayoutPrediction.num_dropped_centerlines`.

Coordinates pass through unchanged, in metres in the patch frame (x forward, y left), which is
what MapTR's and StreamMapNet's Argoverse 2 configs use; MapTR's nuScenes configs predict in the
LiDAR frame (x right, y forward) and need rotating first.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mapdiffusion.data.errors import DataFormatError, MissingFieldError, check_finite, describe
from mapdiffusion.data.schema import ElementClass


class Layout(str, enum.Enum):
    """Prediction layouts of host map estimators."""

    MAPTR = "maptr"
    STREAMMAPNET = "streammapnet"


class CenterlinePolicy(str, enum.Enum):
    """What :func:`to_layout` does with CENTERLINE elements, which the layouts cannot label."""

    RAISE = "raise"
    DROP = "drop"


LAYOUT_LABELS: dict[Layout, dict[ElementClass, int]] = {
    Layout.MAPTR: {ElementClass.DIVIDER: 0, ElementClass.PED_CROSSING: 1, ElementClass.BOUNDARY: 2},
    Layout.STREAMMAPNET: {
        ElementClass.PED_CROSSING: 0,
        ElementClass.DIVIDER: 1,
        ElementClass.BOUNDARY: 2,
    },
}
"""Label id of each element class in each layout."""

_KEYS = {
    "vectors": ("vectors", "pts_3d"),
    "labels": ("labels", "labels_3d"),
    "scores": ("scores", "scores_3d"),
}


@dataclass(frozen=True)
class LayoutPrediction:
    """Elements in a host's layout.

    Shapes:
        vectors: ``(N, P, 2)`` float32 (m); labels: ``(N,)`` int64 host ids;
        scores: ``(N,)`` float32.
    """

    vectors: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    layout: Layout
    num_dropped_centerlines: int = 0

    def as_dict(self) -> dict[str, np.ndarray]:
        """``{"vectors", "labels", "scores"}``, the host's prediction dict."""
        return {"vectors": self.vectors, "labels": self.labels, "scores": self.scores}


@dataclass(frozen=True)
class ElementArrays:
    """Elements in this package's classes, as read from a host layout.

    Shapes:
        points: ``(N, P, 2)`` float32 (m); classes: ``(N,)`` int64 :class:`ElementClass`
        values; scores: ``(N,)`` float32; mask: ``(N,)`` bool, all True.
    """

    points: np.ndarray
    classes: np.ndarray
    scores: np.ndarray
    mask: np.ndarray


def _numpy(value: object) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor, without importing torch
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _numbers(value: object, dtype: type, key: str, source: str) -> np.ndarray:
    """``value`` (array, list or tensor) as a finite array of ``dtype``."""
    try:
        array = np.asarray(_numpy(value), dtype=np.float64).astype(dtype)
    except (TypeError, ValueError, OverflowError) as e:  # strings, ragged lists, dicts ...
        raise DataFormatError(source, key, f"expected an array of numbers ({describe(e)})") from None
    check_finite(array, source, key)  # after the cast: float32 overflows where float64 does not
    return array


def to_layout(
    points: np.ndarray,
    classes: np.ndarray,
    layout: Layout | str,
    *,
    mask: np.ndarray | None = None,
    scores: np.ndarray | None = None,
    centerlines: CenterlinePolicy | str = CenterlinePolicy.RAISE,
) -> LayoutPrediction:
    """Convert one patch's elements to a host layout.

    Args:
        points: ``(N, P, 2)`` element points (m), e.g. :attr:`MapPatch.points`.
        classes: ``(N,)`` :class:`ElementClass` values.
        layout: the host layout.
        mask: ``(N,)`` True = valid; masked-out elements are left out. All valid when None.
        scores: ``(N,)`` confidences; ones when None (ground truth).
        centerlines: what to do with CENTERLINE elements (see :class:`CenterlinePolicy`).

    Returns:
        The elements in the host's ids, in input order.

    Raises:
        ValueError: shapes disagree, or there are valid centerlines and ``centerlines`` is RAISE.
    """
    layout, centerlines = Layout(layout), CenterlinePolicy(centerlines)
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 3 or points.shape[-1] != 2:
        raise ValueError(f"points must have shape (N, P, 2), got {points.shape}")
    n = len(points)
    classes = np.asarray(classes, dtype=np.int64)
    mask = np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    scores = np.ones(n, dtype=np.float32) if scores is None else np.asarray(scores, dtype=np.float32)
    for name, value in (("classes", classes), ("mask", mask), ("scores", scores)):
        if value.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {value.shape}")
    is_center = mask & (classes == ElementClass.CENTERLINE)
    dropped = int(is_center.sum())
    if dropped and centerlines == CenterlinePolicy.RAISE:
        raise ValueError(
            f"{dropped} centerline elements have no label in the {layout.value} layout; pass "
            "centerlines='drop' to leave them out (the count is reported), or filter them first"
        )
    keep = mask & ~is_center
    table = LAYOUT_LABELS[layout]
    lookup = np.full(len(ElementClass), -1, dtype=np.int64)
    for cls, label in table.items():
        lookup[cls] = label
    labels = lookup[classes[keep]]
    return LayoutPrediction(
        vectors=points[keep],
        labels=labels,
        scores=scores[keep],
        layout=layout,
        num_dropped_centerlines=dropped,
    )


def from_layout(
    prediction: Mapping[str, object], layout: Layout | str, *, source: str = "prediction"
) -> ElementArrays:
    """Read a host's prediction dict into this package's classes.

    Args:
        prediction: ``vectors``/``pts_3d`` ``(N, P, 2)`` (m), ``labels``/``labels_3d`` ``(N,)``
            and optionally ``scores``/``scores_3d`` ``(N,)`` (ones when absent); numpy arrays,
            lists or CPU/GPU torch tensors.
        layout: the host layout.
        source: where the prediction came from (a file name, say), named in errors.

    Raises:
        MissingFieldError: (a ``KeyError`` and a ``DataFormatError``) vectors or labels are missing.
        DataFormatError: (a ``ValueError``) ``prediction`` is not a mapping, a value is not an
            array of finite numbers, shapes disagree, or a label is not an integer id of ``layout``.
    """
    layout = Layout(layout)
    if not isinstance(prediction, Mapping):
        raise DataFormatError(source, "<prediction>", f"expected a mapping, got {type(prediction).__name__}")
    found: dict[str, str | None] = {}
    for field, names in _KEYS.items():
        key = next((k for k in names if k in prediction), None)
        if key is None and field != "scores":
            raise MissingFieldError(
                source,
                field,
                f"prediction needs one of the keys {names}; it has {sorted(map(str, prediction))}",
            )
        found[field] = key
    vectors = _numbers(prediction[found["vectors"]], np.float32, found["vectors"], source)
    if vectors.ndim != 3 or vectors.shape[-1] != 2:
        raise DataFormatError(
            source, found["vectors"], f"vectors must have shape (N, P, 2), got {vectors.shape}"
        )
    n = len(vectors)
    labels = _numbers(prediction[found["labels"]], np.float64, found["labels"], source).reshape(-1)
    fractional = labels[labels != np.round(labels)]
    if len(fractional):
        raise DataFormatError(
            source, found["labels"], f"labels must be integer ids, got {fractional[:5].tolist()}"
        )
    labels = labels.astype(np.int64)
    scores = (
        np.ones(n, np.float32)
        if found["scores"] is None
        else _numbers(prediction[found["scores"]], np.float32, found["scores"], source).reshape(-1)
    )
    if labels.shape != (n,) or scores.shape != (n,):
        raise DataFormatError(
            source,
            found["labels"] if labels.shape != (n,) else found["scores"],
            f"labels and scores must have shape ({n},), got {labels.shape} and {scores.shape}",
        )
    inverse = {label: cls for cls, label in LAYOUT_LABELS[layout].items()}
    unknown = sorted(set(labels.tolist()) - set(inverse))
    if unknown:
        raise DataFormatError(
            source, found["labels"], f"labels {unknown} are not {layout.value} ids {sorted(inverse)}"
        )
    classes = np.array([int(inverse[label]) for label in labels.tolist()], dtype=np.int64)
    return ElementArrays(points=vectors, classes=classes, scores=scores, mask=np.ones(n, dtype=bool))
