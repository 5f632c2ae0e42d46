"""The result files MapTR and StreamMapNet write, read into element arrays and written back.

Both write one JSON file with a ``results`` dict keyed by sample token:

* **StreamMapNet** (``submission_vector.json``): ``results[token] = {"vectors": [[[x, y], …], …],
  "scores": [...], "labels": [...]}``, labels in :data:`~mapdiffusion.data.layouts.LAYOUT_LABELS`'s
  StreamMapNet ids.
* **MapTR** (``nuscmap_results.json``): ``results[token] = [{"pts": [[x, y], …], "pts_num": n,
  "cls_name": …, "type": label, "confidence_level": score, …}, …]``, MapTR ids.

The ground truth a refiner trains against may come in the same layout (scores optional) or as
MapTR's ground-truth file, ``{"GTs": [{"sample_token": …, "vectors": [{"pts": …, "type": …}, …]}]}``.

:func:`write_result_file` writes the file back with only the element points replaced (and, when
asked, a per-point ``spread`` added to each element), everything else as read, so the user's own
evaluation code runs on it unchanged.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapdiffusion.data.errors import DataFormatError
from mapdiffusion.data.layouts import LAYOUT_LABELS, Layout


class ResultFileError(DataFormatError):
    """A result or ground-truth file that does not fit its layout; names the file and the field."""


@dataclass
class SampleElements:
    """The elements of one sample, as read. ``points[i]`` is ``(P_i, 2)`` float64 (m); ``classes``
    ``(N,)`` int64 :class:`~mapdiffusion.data.schema.ElementClass` values; ``scores`` ``(N,)``."""

    points: list[np.ndarray]
    classes: np.ndarray
    scores: np.ndarray


@dataclass
class ResultFile:
    """A result file: its layout, the samples' elements in token order, and the JSON as loaded."""

    path: Path
    layout: Layout
    samples: dict[str, SampleElements]
    raw: dict


def _load_json(path: Path) -> object:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise
    except OSError as e:
        raise ResultFileError(path, "<file>", f"cannot be read ({e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise ResultFileError(path, "<file>", f"is not valid JSON ({e})") from None


def _points(value: object, path: Path, field: str) -> np.ndarray:
    try:
        pts = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ResultFileError(path, field, "must be a list of [x, y] points") from None
    if pts.ndim != 2 or pts.shape[1] not in (2, 3) or len(pts) < 2:
        raise ResultFileError(path, field, f"must have shape (P >= 2, 2), got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ResultFileError(path, field, "holds NaN or inf")
    if np.abs(pts).max() > np.finfo(np.float32).max:
        raise ResultFileError(
            path, field, "holds values beyond float32 range (the refiner computes in float32)"
        )
    return pts[:, :2]


def _number(value: object, path: Path, field: str) -> float:
    if isinstance(value, list) and len(value) == 1:  # numpy scalars dumped as one-element lists
        value = value[0]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ResultFileError(path, field, f"must be a finite number, got {value!r}")
    return float(value)


def _classes(labels: list[float], layout: Layout, path: Path, field: str) -> np.ndarray:
    inverse = {label: int(cls) for cls, label in LAYOUT_LABELS[layout].items()}
    out = []
    for i, label in enumerate(labels):
        if label != int(label) or int(label) not in inverse:
            raise ResultFileError(
                path, f"{field}[{i}]", f"{label!r} is not a {layout.value} id {sorted(inverse)}"
            )
        out.append(inverse[int(label)])
    return np.asarray(out, dtype=np.int64)


def _streammapnet_sample(entry: object, path: Path, where: str, need_scores: bool) -> SampleElements:
    if not isinstance(entry, dict):
        raise ResultFileError(path, where, f"must be a dict with vectors/labels, got {type(entry).__name__}")
    for key in ("vectors", "labels") + (("scores",) if need_scores else ()):
        if not isinstance(entry.get(key), list):
            raise ResultFileError(path, f"{where}.{key}", "is missing or not a list")
    vectors, labels = entry["vectors"], entry["labels"]
    scores = entry.get("scores", [1.0] * len(vectors))
    if not isinstance(scores, list) or not len(vectors) == len(labels) == len(scores):
        raise ResultFileError(path, where, "vectors, labels and scores must be lists of one length")
    points = [_points(v, path, f"{where}.vectors[{i}]") for i, v in enumerate(vectors)]
    labs = [_number(v, path, f"{where}.labels[{i}]") for i, v in enumerate(labels)]
    return SampleElements(
        points,
        _classes(labs, Layout.STREAMMAPNET, path, f"{where}.labels"),
        np.asarray([_number(v, path, f"{where}.scores[{i}]") for i, v in enumerate(scores)]),
    )


def _maptr_sample(entry: object, path: Path, where: str, need_scores: bool) -> SampleElements:
    if not isinstance(entry, list):
        raise ResultFileError(path, where, f"must be a list of elements, got {type(entry).__name__}")
    points, labels, scores = [], [], []
    for i, el in enumerate(entry):
        field = f"{where}[{i}]"
        if not isinstance(el, dict) or "pts" not in el or "type" not in el:
            raise ResultFileError(path, field, "must be a dict with 'pts' and 'type'")
        points.append(_points(el["pts"], path, f"{field}.pts"))
        labels.append(_number(el["type"], path, f"{field}.type"))
        if need_scores and "confidence_level" not in el:
            raise ResultFileError(path, f"{field}.confidence_level", "is missing")
        scores.append(_number(el.get("confidence_level", 1.0), path, f"{field}.confidence_level"))
    return SampleElements(
        points, _classes(labels, Layout.MAPTR, path, f"{where}.type"), np.asarray(scores, np.float64)
    )


def detect_layout(results: dict) -> Layout | None:
    """The layout of a ``results`` dict from its first sample, None when it has no sample."""
    for entry in results.values():
        return Layout.MAPTR if isinstance(entry, list) else Layout.STREAMMAPNET
    return None


def read_result_file(
    path: str | Path, layout: Layout | str | None = None, need_scores: bool = True
) -> ResultFile:
    """Read a MapTR or StreamMapNet result file (``layout`` detected from it when None).

    Raises:
        ResultFileError: not JSON, no ``results`` dict, or an element that does not fit the
            layout (the message names the file and the field, e.g. ``results.<token>.vectors[3]``).
    """
    path = Path(path)
    raw = _load_json(path)
    if not isinstance(raw, dict) or not isinstance(raw.get("results"), dict):
        raise ResultFileError(path, "results", "must be a dict keyed by sample token")
    found = detect_layout(raw["results"])
    layout = Layout(layout) if layout is not None else (found or Layout.STREAMMAPNET)
    read = _maptr_sample if layout == Layout.MAPTR else _streammapnet_sample
    samples = {
        str(token): read(entry, path, f"results.{token}", need_scores)
        for token, entry in raw["results"].items()
    }
    return ResultFile(path, layout, samples, raw)


def read_ground_truth(path: str | Path, layout: Layout | str | None = None) -> dict[str, SampleElements]:
    """Ground-truth elements per sample token: a result-layout file (scores optional) or MapTR's
    ground-truth file (``{"GTs": [...]}``, MapTR ids).

    Raises:
        ResultFileError: as :func:`read_result_file`.
    """
    path = Path(path)
    raw = _load_json(path)
    if isinstance(raw, dict) and "GTs" in raw:
        if not isinstance(raw["GTs"], list):
            raise ResultFileError(path, "GTs", "must be a list of samples")
        out = {}
        for i, sample in enumerate(raw["GTs"]):
            if not isinstance(sample, dict) or "sample_token" not in sample:
                raise ResultFileError(path, f"GTs[{i}]", "must be a dict with sample_token and vectors")
            out[str(sample["sample_token"])] = _maptr_sample(
                sample.get("vectors"), path, f"GTs[{i}].vectors", need_scores=False
            )
        return out
    return read_result_file(path, layout, need_scores=False).samples


def write_result_file(
    result: ResultFile,
    path: str | Path,
    refined: dict[str, list[np.ndarray]],
    spread: dict[str, list[np.ndarray]] | None = None,
) -> None:
    """Write ``result`` to ``path`` with each sample's element points replaced by ``refined[token]``
    (a list of ``(P_i, 2)`` arrays, one per element, in file order) and, with ``spread``, a
    per-point ``spread`` list (m) added to each element. Every other field is written as read.

    Raises:
        ValueError: ``refined`` misses a sample or an element's shape differs from the file's.
    """
    raw = copy.deepcopy(result.raw)
    for token, sample in result.samples.items():
        if token not in refined or len(refined[token]) != len(sample.points):
            raise ValueError(f"refined must hold {len(sample.points)} elements for sample {token!r}")
        entry = raw["results"][token]
        for i, (old, new) in enumerate(zip(sample.points, refined[token])):
            new = np.asarray(new, dtype=np.float64)
            if new.shape != old.shape:
                raise ValueError(f"refined[{token!r}][{i}] must have shape {old.shape}, got {new.shape}")
            el = entry[i] if result.layout == Layout.MAPTR else None
            src = el["pts"] if el is not None else entry["vectors"][i]
            pts = [list(map(float, p)) + list(q[2:]) for p, q in zip(new, src)]  # keep a z column
            if el is not None:
                el["pts"] = pts
            else:
                entry["vectors"][i] = pts
            if spread is not None:
                values = [float(v) for v in np.asarray(spread[token][i]).reshape(-1)]
                if el is not None:
                    el["spread"] = values
                else:
                    entry.setdefault("spread", [None] * len(sample.points))[i] = values
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(raw, f)
