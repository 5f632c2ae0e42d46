"""Argoverse 2 maps (``log_map_archive_*.json``) and the scene readers for forecasting scenarios
and sensor logs.

Map elements follow the online-mapping convention of MapTR/StreamMapNet on Argoverse 2:

* DIVIDER: left/right lane boundaries whose mark type is not ``NONE``/``UNKNOWN``; a boundary
  shared by two neighbouring lanes is kept once (either direction), dividers that run along
  a drivable-area edge are dropped (they duplicate a BOUNDARY), and dividers that continue one
  another end to end (successive lane segments) are joined;
* BOUNDARY: the outline of the union of the drivable areas, i.e. the polygon edges that no other
  drivable area covers, as open or closed polylines;
* PED_CROSSING: each crossing as a closed polygon ``edge1 + reversed(edge2)`` (MapTR's and
  StreamMapNet's ``polygon_ped=True``), the first vertex repeated at the end;
* CENTERLINE: per lane segment, both boundaries resampled to 10 points by 3-D arc length and
  averaged, as ``av2.map.map_api.ArgoverseStaticMap.get_lane_segment_centerline`` does (sensor-log
  maps store no centerlines; where forecasting maps do, this rule at their point count reproduces
  them to ~1 cm, while the 10-point lines cut curves by up to ~10 cm).

The scene readers combine a map with the tracks of :mod:`mapdiffusion.data.av2_tracks` (which
need pyarrow, ``pip install 'mapdiffusion[data]'``, imported on first use).

Bad input raises :class:`~mapdiffusion.data.errors.DataFormatError` naming the file and the field
(``lane_segments[<id>].left_lane_boundary[3].x``); coordinates must be finite.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from mapdiffusion.data.av2_tracks import (
    read_av2_forecasting_tracks,
    read_av2_sensor_tracks,
)
from mapdiffusion.data.errors import FILE_FIELD, DataFormatError, MissingFieldError, check_finite
from mapdiffusion.data.schema import ElementClass, MapData, Scene
from mapdiffusion.geometry import (
    concatenate_chain,
    distance_to_polylines,
    join_polylines,
    points_in_polygon,
    polyline_length,
    resample_polyline,
)

NUM_CENTERLINE_POINTS = 10
"""Points per derived centerline, as ``av2.geometry.interpolate.NUM_CENTERLINE_INTERP_PTS``."""
NO_MARK_TYPES = frozenset({"NONE", "UNKNOWN"})
"""Lane mark types that are not painted dividers."""


_NUMBER = frozenset({int, float})


def _xyz(points: object, field: str, path: Path, min_points: int) -> np.ndarray:
    """``(K, 3)`` from a list of ``{x, y[, z]}`` objects with finite coordinates."""
    if not isinstance(points, list):
        raise DataFormatError(path, field, f"expected a list of points, got {type(points).__name__}")
    if len(points) < min_points:
        raise DataFormatError(path, field, f"has {len(points)} points, needs at least {min_points}")
    rows = []
    for k, p in enumerate(points):
        if not isinstance(p, dict):
            raise DataFormatError(
                path, f"{field}[{k}]", f"expected a point {{x, y[, z]}}, got {type(p).__name__}"
            )
        row = [p.get("x"), p.get("y"), p.get("z", 0.0)]
        for key, value in zip("xyz", row, strict=True):
            if type(value) not in _NUMBER:
                problem = "missing" if value is None and key not in p else f"expected a number, got {value!r}"
                raise DataFormatError(path, f"{field}[{k}].{key}", problem)
        rows.append(row)
    try:
        out = np.array(rows, dtype=np.float64)
    except OverflowError:  # an integer beyond float64
        raise DataFormatError(path, field, "has a coordinate too large for a float") from None
    check_finite(out, path, field)
    return out


def _load_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_bytes())
    except ValueError as e:  # json.JSONDecodeError, UnicodeDecodeError
        raise DataFormatError(path, FILE_FIELD, f"not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise DataFormatError(path, FILE_FIELD, f"expected a JSON object, got {type(data).__name__}")
    return data


def _entries(data: dict, key: str, path: Path) -> dict[str, dict]:
    """``data[key]``, an object of id -> entry objects ({} when absent)."""
    table = data.get(key, {})
    if not isinstance(table, dict):
        raise DataFormatError(path, key, f"expected a JSON object of id -> entry, got {type(table).__name__}")
    for entry_id, entry in table.items():
        if not isinstance(entry, dict):
            raise DataFormatError(
                path, f"{key}[{entry_id}]", f"expected a JSON object, got {type(entry).__name__}"
            )
    return table


def _member(entry: dict, key: str, field: str, path: Path) -> object:
    try:
        return entry[key]
    except KeyError:
        raise MissingFieldError(path, f"{field}.{key}", "missing") from None


def av2_centerline(
    left: np.ndarray, right: np.ndarray, num_points: int = NUM_CENTERLINE_POINTS
) -> np.ndarray:
    """The av2 API's lane centerline: both boundaries resampled by arc length, then averaged.

    Shapes:
        left, right: ``(K_l, D)`` and ``(K_r, D)`` (m), D = 2 or 3; returns ``(num_points, D)``.
    """
    return 0.5 * (resample_polyline(left, num_points) + resample_polyline(right, num_points))


def drivable_area_boundaries(
    polygons: list[np.ndarray], tolerance: float = 0.05, max_edge: float = 1.0
) -> list[np.ndarray]:
    """The outline of the union of drivable-area polygons, without shapely.

    Each polygon edge is split into pieces of at most ``max_edge``; a piece whose midpoint lies
    inside another polygon or within ``tolerance`` of its outline is interior to the union and
    removed. The remaining runs are the boundary: runs that meet end to end (pieces of
    neighbouring polygons) are joined, a ring with nothing removed stays closed, and the vertices
    added by the splitting are dropped again.

    Args:
        polygons: ``(K, 2)`` rings (m), closed or not.
        tolerance: distance (m) below which an edge counts as shared with another polygon.
        max_edge: longest piece (m) that is classified as a whole.

    Returns:
        Polylines ``(K_i, 2)`` (m).
    """
    rings = []
    for poly in polygons:
        ring = np.asarray(poly, dtype=np.float64)[:, :2]
        if np.array_equal(ring[0], ring[-1]):
            ring = ring[:-1]
        closed = np.concatenate([ring, ring[:1]])
        pieces = [closed[:1]]
        for a, b in zip(closed[:-1], closed[1:], strict=True):
            n = max(1, int(np.ceil(np.linalg.norm(b - a) / max_edge)))
            pieces.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
        rings.append(np.concatenate(pieces))
    boxes = [(r.min(0) - tolerance, r.max(0) + tolerance) for r in rings]
    out: list[np.ndarray] = []
    for i, ring in enumerate(rings):
        mids = 0.5 * (ring[:-1] + ring[1:])
        shared = np.zeros(len(mids), dtype=bool)
        for j, other in enumerate(rings):
            if j == i or (boxes[j][0] > boxes[i][1]).any() or (boxes[j][1] < boxes[i][0]).any():
                continue
            shared |= points_in_polygon(mids, other[:-1])
            shared |= distance_to_polylines(mids, [other], tolerance) < tolerance
        if not shared.any():
            out.append(ring)
            continue
        start = int(np.argmax(shared))  # rotate so that the walk starts on a removed edge
        order = (np.arange(len(mids)) + start) % len(mids)
        run: list[int] = []
        for k in [*order, order[0]]:
            if not shared[k]:
                run.append(k)
            elif run:
                out.append(np.concatenate([ring[run], ring[run[-1] + 1][None]]))
                run = []
    out = [concatenate_chain(out, chain) for chain in join_polylines(out, tolerance)]
    return [_drop_collinear(line) for line in out if polyline_length(line) > 0.0]


def _drop_collinear(line: np.ndarray, tolerance: float = 1e-6) -> np.ndarray:
    """Remove interior vertices that lie on the straight segment between their neighbours."""
    if len(line) < 3:
        return line
    a, b = line[1:-1] - line[:-2], line[2:] - line[1:-1]
    cross = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    straight = (cross <= tolerance * np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)) & (
        (a * b).sum(1) > 0
    )
    return line[np.concatenate([[True], ~straight, [True]])]


def _near_fraction(line: np.ndarray, others: list[np.ndarray], radius: float, step: float) -> float:
    n = max(2, int(np.ceil(polyline_length(line) / step)) + 1)
    return float((distance_to_polylines(resample_polyline(line, n), others, radius) < radius).mean())


def city_from_map_path(path: Path) -> str | None:
    """The three-letter city code in a sensor-log map name (``..____PIT_city_47896.json``)."""
    match = re.search(r"_([A-Z]{3})_city_\d+", Path(path).name)
    return match.group(1) if match else None


def read_av2_map(
    path: str | Path, *, city: str | None = None, remove_boundary_dividers: bool = True
) -> MapData:
    """Read a ``log_map_archive_*.json`` map into :class:`MapData` (see the module docstring).

    Args:
        path: the JSON file.
        city: three-letter city code for the frame name; read from the file name when None.
        remove_boundary_dividers: drop dividers of which at least half the length lies within
            0.3 m of a drivable-area boundary (StreamMapNet's rule, without shapely).

    Returns:
        The map in the city frame ``"av2:city:<CITY>"`` (``"av2:city:unknown"`` if not known).

    Raises:
        FileNotFoundError: the file does not exist.
        DataFormatError: (a ``ValueError``) the file is not JSON, lacks ``lane_segments``, or an
            entry has a missing key, a value of the wrong type, too few points or non-finite
            coordinates.
    """
    path = Path(path)
    data = _load_json(path)
    if "lane_segments" not in data:
        raise MissingFieldError(path, "lane_segments", "missing: this is not an Argoverse 2 map")
    city = city or city_from_map_path(path) or "unknown"

    dividers: list[tuple[str, np.ndarray]] = []
    seen: set[bytes] = set()
    centerlines: list[tuple[str, np.ndarray]] = []
    for seg_id, seg in _entries(data, "lane_segments", path).items():
        field = f"lane_segments[{seg_id}]"
        left, right = (
            _xyz(_member(seg, f"{side}_lane_boundary", field, path), f"{field}.{side}_lane_boundary", path, 2)
            for side in ("left", "right")
        )
        centerlines.append((f"lane:{seg_id}:centerline", av2_centerline(left, right)[:, :2]))
        for side, bound in (("left", left), ("right", right)):
            mark = seg.get(f"{side}_lane_mark_type", "NONE")
            if not isinstance(mark, str):
                raise DataFormatError(
                    path, f"{field}.{side}_lane_mark_type", f"expected a string, got {mark!r}"
                )
            if mark in NO_MARK_TYPES:
                continue
            line = bound[:, :2]
            key, key_rev = (np.round(x * 100).astype(np.int64).tobytes() for x in (line, line[::-1]))
            if key in seen or key_rev in seen:
                continue
            seen.add(key)
            dividers.append((f"lane:{seg_id}:{side}", line))

    areas = [
        (
            str(k),
            _xyz(
                _member(a, "area_boundary", f"drivable_areas[{k}]", path),
                f"drivable_areas[{k}].area_boundary",
                path,
                3,
            )[:, :2],
        )
        for k, a in _entries(data, "drivable_areas", path).items()
    ]
    boundaries = drivable_area_boundaries([a for _, a in areas])
    if remove_boundary_dividers and boundaries:
        dividers = [(i, d) for i, d in dividers if _near_fraction(d, boundaries, 0.3, 0.5) < 0.5]
    lines = [d for _, d in dividers]
    dividers = [
        ("+".join(dividers[c if c >= 0 else ~c][0] for c in chain), concatenate_chain(lines, chain))
        for chain in join_polylines(lines)
    ]

    crossings = []
    for pc_id, pc in _entries(data, "pedestrian_crossings", path).items():
        field = f"pedestrian_crossings[{pc_id}]"
        edge1, edge2 = (
            _xyz(_member(pc, edge, field, path), f"{field}.{edge}", path, 1)[:, :2]
            for edge in ("edge1", "edge2")
        )
        ring = np.concatenate([edge1, edge2[::-1], edge1[:1]])
        crossings.append((f"crossing:{pc_id}", ring))

    named = (
        [(i, e, ElementClass.DIVIDER) for i, e in dividers]
        + [(f"boundary:{k}", b, ElementClass.BOUNDARY) for k, b in enumerate(boundaries)]
        + [(i, e, ElementClass.PED_CROSSING) for i, e in crossings]
        + [(i, e, ElementClass.CENTERLINE) for i, e in centerlines]
    )
    try:  # finite inputs can still overflow to inf (coordinates near 1e308)
        return MapData(
            elements=[e for _, e, _ in named],
            classes=[c for _, _, c in named],
            frame=f"av2:city:{city}",
            source=path.name,
            drivable_areas=[a for _, a in areas],
            element_ids=[i for i, _, _ in named],
        )
    except ValueError as e:
        raise DataFormatError(path, "lane_segments", str(e)) from e


def _one(folder: Path, pattern: str) -> Path:
    found = sorted(folder.glob(pattern))
    if len(found) != 1:
        raise FileNotFoundError(f"expected one {pattern} in {folder}, found {len(found)}")
    return found[0]


def read_av2_forecasting_scenario(folder: str | Path, name: str | None = None) -> Scene:
    """A forecasting scenario folder (``scenario_*.parquet`` + ``log_map_archive_*.json``)."""
    folder = Path(folder)
    tracks = read_av2_forecasting_tracks(_one(folder, "scenario_*.parquet"))
    city = tracks.frame.rsplit(":", 1)[-1]
    av2_map = read_av2_map(_one(folder, "log_map_archive_*.json"), city=city)
    return Scene(map=av2_map, tracks=tracks, name=name or f"av2-forecasting:{folder.name[:8]}")


def read_av2_sensor_log(folder: str | Path, name: str | None = None) -> Scene:
    """A sensor-log folder (annotations, ``city_SE3_egovehicle.feather``, ``map/``)."""
    folder = Path(folder)
    map_dir = folder / "map" if (folder / "map").is_dir() else folder
    av2_map = read_av2_map(_one(map_dir, "log_map_archive_*.json"))
    tracks = read_av2_sensor_tracks(folder, frame=av2_map.frame)
    return Scene(map=av2_map, tracks=tracks, name=name or f"av2-sensor:{folder.name[:8]}")
