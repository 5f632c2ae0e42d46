"""QCNet's map fields from an online map (MapTR / StreamMapNet polylines), matched to the ground truth.

An online mapper predicts a set of polylines with a label and a score each, in its own layout
(:mod:`mapdiffusion.data.layouts`). :func:`online_map_fields` turns one sample of them into the
``HeteroData`` map graph a QCNet map encoder reads and, given the ground-truth map, stores the
matched ground truth beside it under the adapter's ``gt_`` keys
(:mod:`mapdiffusion.adapters.qcnet_ground_truth`), so ``handle.diffusion_loss(data)`` can train on it.

**Online elements onto QCNet polygons.** Online mappers predict dividers, boundaries and pedestrian
crossings, never lane centerlines, so there are no lanes with left and right boundaries to build.
Each online element becomes one ``map_polygon`` and its ``P`` points become the polygon's ``P - 1``
``map_point`` s (segment starts, with the segment's heading (rad) and length (m)), by
:func:`~mapdiffusion.models.map_heterodata.map_to_heterodata` with the element's
:class:`~mapdiffusion.data.schema.ElementClass`; the QCNet types come from its encodings (for
``argoverse_v2``: dividers and boundaries are ``VEHICLE`` polygons with ``DASHED_WHITE`` and ``NONE``
points, pedestrian crossings ``PEDESTRIAN`` polygons with ``CROSSWALK`` points; every point
``CENTER``). No lane topology is predicted, so the graph has no pl2pl edges of its own; the encoder
adds its radius graph.

**Matching.** Online and ground-truth elements are paired by Hungarian matching on Chamfer distance
within each class (:func:`~mapdiffusion.evaluation.matching.match_elements`, as MapTR and
StreamMapNet match in training); pairs farther than ``max_distance`` stay unmatched. Each matched
ground-truth element is resampled by arc length to its online element's ``P`` points and oriented
like it (:func:`~mapdiffusion.evaluation.matching.align_target`), then converted the same way, so
point ``i`` and polygon ``n`` of the online fields correspond to point ``i`` and polygon ``n`` of
the ``gt_`` fields.

* **False positives** (online elements matched to nothing) stay in the map: the predictor sees
  them. They have no ground truth: ``gt_valid`` (:data:`GT_POLYGON_VALID`, :data:`GT_POINT_VALID`)
  is False on their polygon and points (their ``gt_`` geometry is a placeholder, their own online
  geometry), and the adapter's ``diffusion_loss`` leaves out every row that touches them (pt2pl and
  cart: the point or its polygon; pl2pl: either polygon).
* **Missed** ground-truth elements (matched by no online element) are not in the fields; their
  indices and counts are in the :class:`MatchReport`.
* Ground-truth elements of a class the layout cannot label (centerlines) cannot be matched; they
  are left out and counted as ``ignored``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch_geometric.data import HeteroData

from mapdiffusion.data.layouts import LAYOUT_LABELS, Layout, from_layout
from mapdiffusion.data.schema import ElementClass
from mapdiffusion.evaluation.matching import align_target, match_elements
from mapdiffusion.models.map_heterodata import ElementEncoding, map_to_heterodata
from mapdiffusion.models.qcnet_fields import PT2PL

from .qcnet_ground_truth import with_ground_truth

#: Whether each polygon / point has a ground truth (False: a false positive), ``(N,)`` bool,
#: indexed like ``data['map_polygon']`` / ``data['map_point']``: ``(node type, key)``.
GT_POLYGON_VALID = ("map_polygon", "gt_valid")
GT_POINT_VALID = ("map_point", "gt_valid")


@dataclass(frozen=True)
class MatchReport:
    """How an online map matched its ground truth.

    Indices into the ground truth count its elements as given (masked-out and centerline
    elements included).

    Attributes:
        online_to_gt: ``(N,)`` int64, the ground-truth element of every polygon; -1 for a false
            positive.
        distance: ``(N,)`` float64 Chamfer distance (m) to it; inf for a false positive.
        missed: ``(M_missed,)`` int64 ground-truth elements no online element matched.
        missed_classes: ``(M_missed,)`` int64 their :class:`ElementClass`.
        ignored: ``(M_ignored,)`` int64 ground-truth elements of classes the layout cannot label.
        ignored_classes: ``(M_ignored,)`` int64 their :class:`ElementClass`.
        classes: ``(N,)`` int64 :class:`ElementClass` of every polygon.
    """

    online_to_gt: np.ndarray
    distance: np.ndarray
    missed: np.ndarray
    missed_classes: np.ndarray
    ignored: np.ndarray
    ignored_classes: np.ndarray
    classes: np.ndarray

    @property
    def num_matched(self) -> int:
        return int((self.online_to_gt >= 0).sum())

    @property
    def num_false_positives(self) -> int:
        return int((self.online_to_gt < 0).sum())

    @property
    def num_missed(self) -> int:
        return len(self.missed)

    @property
    def num_ignored(self) -> int:
        return len(self.ignored)

    def per_class(self) -> dict[str, dict[str, int]]:
        """``{class name: {"matched", "false_positives", "missed", "ignored"}}`` for every class
        present in the online map or the ground truth."""
        present = sorted(
            {*self.classes.tolist(), *self.missed_classes.tolist(), *self.ignored_classes.tolist()}
        )
        out = {}
        for c in present:
            online = self.classes == c
            out[ElementClass(c).name] = {
                "matched": int((online & (self.online_to_gt >= 0)).sum()),
                "false_positives": int((online & (self.online_to_gt < 0)).sum()),
                "missed": int((self.missed_classes == c).sum()),
                "ignored": int((self.ignored_classes == c).sum()),
            }
        return out


@dataclass(frozen=True)
class OnlineMapFields:
    """One sample's online map as QCNet map fields, with its matched ground truth.

    Attributes:
        data: the map graph (``map_point``, ``map_polygon``, pt2pl and pl2pl edges); with a
            ground truth also the ``gt_`` fields and ``gt_valid``. Collate several with
            ``torch_geometric.data.Batch.from_data_list``.
        points: ``(N, P, 2)`` float32 online polylines (m), polygon ``n`` from ``points[n]``.
        classes: ``(N,)`` int64 :class:`ElementClass`.
        scores: ``(N,)`` float32 confidences.
        kept: ``(N,)`` int64 index of every polygon's element in the prediction.
        target: ``(N, P, 2)`` float64 ground truth aligned to ``points`` (m), the online polyline
            itself for a false positive; None without a ground truth.
        report: the matching, None without a ground truth.
    """

    data: HeteroData
    points: np.ndarray
    classes: np.ndarray
    scores: np.ndarray
    kept: np.ndarray
    target: np.ndarray | None = None
    report: MatchReport | None = None


def _ground_truth(ground_truth: object, layout: Layout) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The valid polylines ``(Q_m, 2)`` (m), their classes and their indices as given, of a ground
    truth given as a layout dict or as an object with ``points``, ``classes`` (and optionally
    ``mask``)."""
    if isinstance(ground_truth, Mapping):
        arrays = from_layout(ground_truth, layout, source="ground_truth")
        raw, classes, mask = arrays.points, arrays.classes, None
    elif hasattr(ground_truth, "points") and hasattr(ground_truth, "classes"):
        raw, classes, mask = ground_truth.points, ground_truth.classes, getattr(ground_truth, "mask", None)
    else:
        raise TypeError(
            "ground_truth must be a dict in the layout (vectors, labels) or an object with points "
            f"and classes (a MapPatch, say), got {type(ground_truth).__name__}"
        )
    if hasattr(raw, "detach"):  # a torch tensor
        raw = raw.detach().cpu().numpy()
    try:
        polylines = [np.asarray(p, dtype=np.float64) for p in raw]
    except (TypeError, ValueError) as e:
        raise ValueError(f"ground_truth.points must hold (Q, 2) polylines of numbers ({e})") from None
    classes = np.asarray(classes.detach().cpu() if hasattr(classes, "detach") else classes)
    if classes.shape != (len(polylines),) or not np.issubdtype(classes.dtype, np.integer):
        raise ValueError(
            f"ground_truth.classes must be ({len(polylines)},) integer ElementClass values, got "
            f"shape {classes.shape} dtype {classes.dtype}"
        )
    index = np.arange(len(polylines))
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (len(polylines),) or mask.dtype != bool:
            raise ValueError(
                f"ground_truth.mask must be a ({len(polylines)},) bool array, got shape {mask.shape} "
                f"dtype {mask.dtype}"
            )
        polylines = [p for p, ok in zip(polylines, mask.tolist()) if ok]
        classes, index = classes[mask], index[mask]
    for m, p in zip(index.tolist(), polylines):
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
            raise ValueError(f"ground_truth.points[{m}] must have shape (Q, 2) with Q >= 2, got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"ground_truth.points[{m}] has NaN or infinite coordinates")
    unknown = sorted(set(classes.tolist()) - {int(c) for c in ElementClass})
    if unknown:
        raise ValueError(
            f"ground_truth.classes {unknown} are not ElementClass values {[int(c) for c in ElementClass]}"
        )
    return polylines, classes.astype(np.int64), index


def _graph(polylines: np.ndarray, classes: np.ndarray, dataset: str, encodings: Mapping | None) -> HeteroData:
    return map_to_heterodata(
        list(polylines), [ElementClass(int(c)) for c in classes], dataset=dataset, encodings=encodings
    )


def online_map_fields(
    prediction: Mapping[str, object],
    layout: Layout | str,
    ground_truth: Mapping[str, object] | object | None = None,
    *,
    min_score: float = 0.0,
    max_distance: float = 5.0,
    dataset: str = "argoverse_v2",
    encodings: Mapping[str, ElementEncoding] | None = None,
) -> OnlineMapFields:
    """Build QCNet's map fields from one sample of an online map, and match its ground truth.

    Args:
        prediction: the mapper's output dict (``vectors``/``pts_3d`` ``(N, P, 2)`` (m) in the ego
            frame, ``labels``/``labels_3d`` ``(N,)`` ids of ``layout``, optionally
            ``scores``/``scores_3d`` ``(N,)``), as read by
            :func:`~mapdiffusion.data.layouts.from_layout`.
        layout: the mapper's layout (``"maptr"`` or ``"streammapnet"``), which says what its label
            ids mean.
        ground_truth: the map of the same sample in the same frame: a dict in the same layout
            (``vectors``, ``labels``), or an object with ``points`` (``(M, Q, 2)`` or ``M``
            polylines ``(Q_m, 2)``, m), ``classes`` (``(M,)`` :class:`ElementClass`) and optionally
            ``mask`` (``(M,)`` bool, True = valid), such as a
            :class:`~mapdiffusion.data.patches.MapPatch`. None builds the online fields only.
        min_score: online elements scoring below this are left out (MapTR and StreamMapNet emit a
            fixed number of queries, many of them with low scores).
        max_distance: the largest Chamfer distance (m) of a matched pair.
        dataset: the QCNet vocabulary written, ``"argoverse_v2"`` or ``"nuscenes"``.
        encodings: QCNet categories per class name, instead of the dataset's defaults.

    Shapes:
        ``N`` kept online elements of ``P >= 2`` points each: ``map_polygon`` ``N`` nodes,
        ``map_point`` ``N (P - 1)`` nodes; ``gt_position`` ``(·, 2)`` (m), ``gt_orientation``
        ``(·,)`` (rad) and ``gt_valid`` ``(·,)`` bool on both node types.

    Returns:
        The :class:`OnlineMapFields`.

    Raises:
        DataFormatError: (a ``ValueError``) ``prediction`` (or a dict ``ground_truth``) lacks a
            field, holds non-finite values or wrong shapes, or has a label that is not an id of
            ``layout``.
        ValueError: ``layout`` is unknown, the online polylines have fewer than two points,
            ``min_score`` or ``max_distance`` is out of range, or ``ground_truth`` has wrong shapes
            or unknown classes.
        TypeError: ``ground_truth`` is neither a dict nor an object with points and classes.
    """
    layout = Layout(layout)
    if not np.isfinite(min_score):
        raise ValueError(f"min_score must be a finite number, got {min_score}")
    if not max_distance > 0:
        raise ValueError(f"max_distance must be > 0 (m), got {max_distance}")
    online = from_layout(prediction, layout, source="prediction")
    if online.points.shape[1] < 2:
        raise ValueError(
            f"prediction vectors must have shape (N, P, 2) with P >= 2 points, got {online.points.shape}"
        )
    kept = np.flatnonzero(online.scores >= min_score)
    points, classes, scores = online.points[kept], online.classes[kept], online.scores[kept]
    data = _graph(points, classes, dataset, encodings)
    if ground_truth is None:
        return OnlineMapFields(data, points, classes, scores, kept)

    gt_polylines, gt_classes, gt_index = _ground_truth(ground_truth, layout)
    labelled = np.isin(gt_classes, [int(c) for c in LAYOUT_LABELS[layout]])
    usable, ignored = np.flatnonzero(labelled), np.flatnonzero(~labelled)
    matching = match_elements(
        list(points), classes, [gt_polylines[m] for m in usable], gt_classes[usable], max_distance
    )
    matched = matching.online_to_gt >= 0
    target = points.astype(np.float64)  # false positives: their own geometry
    for n in np.flatnonzero(matched):
        target[n] = align_target(points[n], gt_polylines[usable[matching.online_to_gt[n]]])
    data = with_ground_truth(data, _graph(target, classes, dataset, encodings))
    polygon_valid = torch.as_tensor(matched)
    data[GT_POLYGON_VALID[0]][GT_POLYGON_VALID[1]] = polygon_valid
    point_valid = torch.zeros(int(data["map_point"].num_nodes), dtype=torch.bool)
    src, dst = data[PT2PL]["edge_index"]
    point_valid[src] = polygon_valid[dst]
    data[GT_POINT_VALID[0]][GT_POINT_VALID[1]] = point_valid
    online_to_gt = np.full(len(points), -1, np.int64)
    online_to_gt[matched] = gt_index[usable[matching.online_to_gt[matched]]]
    report = MatchReport(
        online_to_gt=online_to_gt,
        distance=matching.distance,
        missed=gt_index[usable[matching.missed]],
        missed_classes=gt_classes[usable[matching.missed]],
        ignored=gt_index[ignored],
        ignored_classes=gt_classes[ignored],
        classes=classes,
    )
    return OnlineMapFields(data, points, classes, scores, kept, target, report)


__all__ = [
    "GT_POINT_VALID",
    "GT_POLYGON_VALID",
    "MatchReport",
    "OnlineMapFields",
    "online_map_fields",
]
