"""Ego-centric map patches in the online-mapping convention, and their padded batches.

A patch is the map seen from a pose (origin in m, heading in rad): elements are moved into the
pose frame (x forward, y left), clipped to the crop ``x_range`` x ``y_range`` (60 m x 30 m by
default, as MapTR/StreamMapNet on Argoverse 2), pieces shorter than ``min_length`` dropped, and
each piece resampled to ``num_points`` points equally spaced by arc length. Polylines are clipped
as lines (an element leaving and re-entering the crop gives two pieces); closed crossings are
clipped as polygons, so a crossing cut by the crop edge stays a closed ring that runs along it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from mapdiffusion.data.schema import ElementClass, MapData
from mapdiffusion.geometry import (
    clip_polygon_to_rect,
    clip_polyline_to_rect,
    polyline_length,
    resample_polyline,
    to_local,
)


@dataclass(frozen=True)
class PatchConfig:
    """How patches are cut.

    Args:
        x_range: ``(xmin, xmax)`` of the crop along the heading (m).
        y_range: ``(ymin, ymax)`` of the crop to the left (m).
        num_points: P, points per element after resampling.
        min_length: clipped pieces shorter than this (m) are dropped.
        classes: element classes to keep.

    Raises:
        ValueError: an empty range, ``num_points < 2``, a negative ``min_length`` or no classes.
    """

    x_range: tuple[float, float] = (-30.0, 30.0)
    y_range: tuple[float, float] = (-15.0, 15.0)
    num_points: int = 20
    min_length: float = 1.0
    classes: tuple[ElementClass, ...] = field(default_factory=lambda: tuple(ElementClass))

    def __post_init__(self) -> None:
        for name in ("x_range", "y_range"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not lo < hi:
                raise ValueError(f"{name} must be (min, max) with min < max, got {getattr(self, name)}")
            object.__setattr__(self, name, (lo, hi))
        if int(self.num_points) < 2:
            raise ValueError(f"num_points must be >= 2, got {self.num_points}")
        if self.min_length < 0:
            raise ValueError(f"min_length must be >= 0 m, got {self.min_length}")
        classes = tuple(ElementClass(int(c)) for c in self.classes)
        if not classes:
            raise ValueError("classes must name at least one ElementClass")
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "num_points", int(self.num_points))
        object.__setattr__(self, "min_length", float(self.min_length))

    def to_dict(self) -> dict:
        """A JSON-serialisable form (class names as strings)."""
        out = asdict(self)
        out["classes"] = [c.name for c in self.classes]
        return out

    @classmethod
    def from_dict(cls, data: dict) -> PatchConfig:
        """Inverse of :meth:`to_dict`."""
        data = dict(data)
        if "classes" in data:
            data["classes"] = tuple(ElementClass[c] for c in data["classes"])
        for key in ("x_range", "y_range"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)


@dataclass(frozen=True)
class MapPatch:
    """The map elements around one pose.

    Args:
        points: ``(N, P, 2)`` float32 element points in the pose frame (m).
        classes: ``(N,)`` int64 :class:`ElementClass` values.
        mask: ``(N,)`` bool, True for real elements (all True as extracted).
        origin: ``(2,)`` position of the pose in the map frame (m).
        heading: yaw of the pose in the map frame (rad).
        scene: name of the scene.
        time_index: index into the scene's track timestamps (-1 when not from a track).
        track_index: index of the track the pose was taken from (-1 when none).

    Raises:
        ValueError: arrays with inconsistent shapes.
    """

    points: np.ndarray
    classes: np.ndarray
    mask: np.ndarray
    origin: np.ndarray
    heading: float
    scene: str = ""
    time_index: int = -1
    track_index: int = -1

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float32)
        if points.ndim != 3 or points.shape[-1] != 2:
            raise ValueError(f"points must have shape (N, P, 2), got {points.shape}")
        n = points.shape[0]
        classes = np.asarray(self.classes, dtype=np.int64).reshape(-1)
        mask = np.asarray(self.mask, dtype=bool).reshape(-1)
        if classes.shape != (n,) or mask.shape != (n,):
            raise ValueError(f"classes and mask must have shape ({n},), got {classes.shape} and {mask.shape}")
        origin = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if origin.shape != (2,):
            raise ValueError(f"origin must have shape (2,), got {origin.shape}")
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "mask", mask)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "heading", float(self.heading))

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class PatchBatch:
    """Patches padded to a common element count.

    Shapes:
        points: ``(B, N, P, 2)`` float32 (m), zeros where padded;
        classes: ``(B, N)`` int64, -1 where padded; mask: ``(B, N)`` bool, True = valid;
        origins: ``(B, 2)`` (m); headings: ``(B,)`` (rad); time_indices, track_indices: ``(B,)``.
    """

    points: np.ndarray
    classes: np.ndarray
    mask: np.ndarray
    origins: np.ndarray
    headings: np.ndarray
    scenes: tuple[str, ...]
    time_indices: np.ndarray
    track_indices: np.ndarray


class _MapIndex:
    """Per-element bounding boxes, to skip elements far from a pose."""

    def __init__(self, map_data: MapData, classes: Sequence[ElementClass]) -> None:
        keep = [i for i, c in enumerate(map_data.classes) if c in classes]
        self.elements = [map_data.elements[i] for i in keep]
        self.classes = [map_data.classes[i] for i in keep]
        self.lo = np.array([e.min(0) for e in self.elements]).reshape(-1, 2)
        self.hi = np.array([e.max(0) for e in self.elements]).reshape(-1, 2)

    def near(self, origin: np.ndarray, radius: float) -> np.ndarray:
        return np.flatnonzero(((self.lo <= origin + radius) & (self.hi >= origin - radius)).all(-1))


def _pieces(local: np.ndarray, cls: ElementClass, config: PatchConfig) -> list[np.ndarray]:
    (xmin, xmax), (ymin, ymax) = config.x_range, config.y_range
    closed = len(local) > 3 and np.array_equal(local[0], local[-1])
    inside = (local[:, 0] >= xmin) & (local[:, 0] <= xmax) & (local[:, 1] >= ymin) & (local[:, 1] <= ymax)
    if inside.all():
        return [local]
    if cls == ElementClass.PED_CROSSING and closed:
        ring = clip_polygon_to_rect(local, config.x_range, config.y_range)
        return [] if ring is None else [ring]
    # Segments with both ends beyond one side of the crop cannot reach it: split there and clip
    # only the runs in between (same result as clipping the whole line, much faster).
    x, y = local[:, 0], local[:, 1]
    away = (
        ((x[:-1] < xmin) & (x[1:] < xmin))
        | ((x[:-1] > xmax) & (x[1:] > xmax))
        | ((y[:-1] < ymin) & (y[1:] < ymin))
        | ((y[:-1] > ymax) & (y[1:] > ymax))
    )
    pieces: list[np.ndarray] = []
    edges = np.flatnonzero(np.diff(np.concatenate([[1], away.astype(np.int8), [1]])))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):  # runs of segments [start, stop)
        pieces += clip_polyline_to_rect(local[start : stop + 1], config.x_range, config.y_range)
    return pieces


def extract_patches(
    map_data: MapData,
    origins: np.ndarray,
    headings: np.ndarray,
    config: PatchConfig | None = None,
    *,
    scene: str = "",
    time_indices: Sequence[int] | None = None,
    track_indices: Sequence[int] | None = None,
) -> list[MapPatch]:
    """Cut one patch per pose (see the module docstring).

    Args:
        map_data: the map, in the same frame as the poses.
        origins: ``(B, 2)`` pose positions (m).
        headings: ``(B,)`` pose yaws (rad).
        config: crop, resampling and classes; the defaults when None.
        scene: scene name recorded in each patch.
        time_indices: ``B`` time indices recorded in the patches (-1 when None).
        track_indices: ``B`` track indices recorded in the patches (-1 when None).

    Returns:
        ``B`` patches; an element cut into several pieces gives several entries of one class.

    Raises:
        ValueError: ``origins`` is not ``(B, 2)`` or ``headings`` is not ``(B,)``.
    """
    config = config or PatchConfig()
    origins = np.asarray(origins, dtype=np.float64)
    headings = np.asarray(headings, dtype=np.float64)
    if origins.ndim != 2 or origins.shape[1] != 2:
        raise ValueError(f"origins must have shape (B, 2), got {origins.shape}")
    if headings.shape != (len(origins),):
        raise ValueError(f"headings must have shape ({len(origins)},), got {headings.shape}")
    count = len(origins)
    time_indices = [-1] * count if time_indices is None else list(time_indices)
    track_indices = [-1] * count if track_indices is None else list(track_indices)
    if len(time_indices) != count or len(track_indices) != count:
        raise ValueError(f"time_indices and track_indices must have {count} entries")
    index = _MapIndex(map_data, config.classes)
    radius = float(np.hypot(np.abs(config.x_range).max(), np.abs(config.y_range).max()))
    patches = []
    for b in range(count):
        points, classes = [], []
        for i in index.near(origins[b], radius):
            local = to_local(index.elements[i], origins[b], headings[b])
            for piece in _pieces(local, index.classes[i], config):
                length = polyline_length(piece)
                if length <= 0.0 or length < config.min_length:
                    continue
                points.append(resample_polyline(piece, config.num_points))
                classes.append(int(index.classes[i]))
        patches.append(
            MapPatch(
                points=np.asarray(points, dtype=np.float32).reshape(-1, config.num_points, 2),
                classes=np.asarray(classes, dtype=np.int64),
                mask=np.ones(len(classes), dtype=bool),
                origin=origins[b],
                heading=headings[b],
                scene=scene,
                time_index=int(time_indices[b]),
                track_index=int(track_indices[b]),
            )
        )
    return patches


def extract_patch(
    map_data: MapData,
    origin: np.ndarray,
    heading: float,
    config: PatchConfig | None = None,
    *,
    scene: str = "",
    time_index: int = -1,
    track_index: int = -1,
) -> MapPatch:
    """One patch at ``origin`` (m) facing ``heading`` (rad); see :func:`extract_patches`."""
    return extract_patches(
        map_data,
        np.asarray(origin, dtype=np.float64).reshape(1, -1)[:, :2],
        np.array([heading]),
        config,
        scene=scene,
        time_indices=[time_index],
        track_indices=[track_index],
    )[0]


def stack_patches(patches: Sequence[MapPatch], num_elements: int | None = None) -> PatchBatch:
    """Pad patches to ``N = num_elements`` (or the largest patch) and stack them.

    Args:
        patches: at least one patch, all with the same P.
        num_elements: N; the largest element count among the patches when None.

    Returns:
        A :class:`PatchBatch` with element masks ``(B, N)``.

    Raises:
        ValueError: no patches, differing P, or a patch with more than ``num_elements`` elements.
    """
    if not patches:
        raise ValueError("patches must hold at least one MapPatch")
    num_points = {p.points.shape[1] for p in patches}
    if len(num_points) != 1:
        raise ValueError(f"all patches must have the same number of points P, got {sorted(num_points)}")
    largest = max(len(p) for p in patches)
    n = largest if num_elements is None else int(num_elements)
    if largest > n:
        raise ValueError(f"num_elements={n} is smaller than the largest patch ({largest} elements)")
    (p_count,) = num_points
    points = np.zeros((len(patches), n, p_count, 2), dtype=np.float32)
    classes = np.full((len(patches), n), -1, dtype=np.int64)
    mask = np.zeros((len(patches), n), dtype=bool)
    for b, patch in enumerate(patches):
        k = len(patch)
        points[b, :k] = np.where(patch.mask[:, None, None], patch.points, 0.0)
        classes[b, :k] = np.where(patch.mask, patch.classes, -1)
        mask[b, :k] = patch.mask
    return PatchBatch(
        points=points,
        classes=classes,
        mask=mask,
        origins=np.stack([p.origin for p in patches]),
        headings=np.array([p.heading for p in patches]),
        scenes=tuple(p.scene for p in patches),
        time_indices=np.array([p.time_index for p in patches], dtype=np.int64),
        track_indices=np.array([p.track_index for p in patches], dtype=np.int64),
    )
