"""Waymo Open Motion scenes in the GPUDrive / Nocturne JSON layout (``*.json.gz`` or ``*.json``).

One file holds one scenario: ``objects[i]`` with ``type``, per-step ``position`` / ``velocity``
(dicts ``{x, y[, z]}``), ``heading`` and ``valid``, and ``length`` / ``width`` [/ ``height``];
``roads[j]`` with ``type`` and ``geometry`` (dicts ``{x, y, z}``); ``tl_states`` (lane id ->
per-step signal ``state`` with ``time_index`` and stop point ``x, y, z``); and, in the newer
writer, ``scenario_id`` and ``metadata`` (``sdc_track_index``, ``tracks_to_predict``).

Map: ``lane`` is a CENTERLINE, ``road_line`` a DIVIDER, ``road_edge`` a BOUNDARY and
``crosswalk`` a PED_CROSSING (a polygon, closed here by repeating its first point).
``driveway``, ``speed_bump``, ``stop_sign`` and unknown types are dropped, as are polylines with
fewer than 2 points and crosswalks with fewer than 3 distinct points; every drop is counted in
the debug log. Only ``x, y`` are kept.

Tracks: 10 Hz from step 0. Where ``valid`` is false the file holds filler (usually ``-10000``,
sometimes ``0`` or a shifted copy of it); the reader stores zeros there and never reads it.

Heading: two generations of the writer are mixed in the wild, one writing radians and one
(unwrapped) degrees, and which keys a file has does not tell which. :func:`heading_unit` finds
the unit from the data (the heading of moving vehicles and cyclists against their direction of
motion), the scene records it in ``attributes["heading_unit"]``, and headings are stored in
radians wrapped to (-pi, pi]. A file whose unit cannot be told is refused, never guessed.

Bad input raises :class:`WomdFormatError` (a
:class:`~mapdiffusion.data.errors.DataFormatError`) naming the file and the field.
"""

from __future__ import annotations

import gzip
import json
import logging
import math
import zlib
from collections import Counter
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mapdiffusion.data.errors import DataFormatError
from mapdiffusion.data.schema import (
    AgentType,
    ElementClass,
    MapData,
    Scene,
    SignalState,
    Tracks,
    TrafficLights,
)

logger = logging.getLogger(__name__)

STEP_S = 0.1
"""Time between steps (s): WOMD is sampled at 10 Hz."""

ROAD_TYPES: dict[str, ElementClass] = {
    "lane": ElementClass.CENTERLINE,
    "road_line": ElementClass.DIVIDER,
    "road_edge": ElementClass.BOUNDARY,
    "crosswalk": ElementClass.PED_CROSSING,
}
"""Road types that become map elements; anything else is dropped and counted."""

OBJECT_TYPES: dict[str, AgentType] = {
    "vehicle": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST,
}
"""Object types; anything else is OTHER."""

SIGNAL_STATES: dict[str, SignalState] = {s.name.lower(): s for s in SignalState}
"""``tl_states`` state strings (``"stop"``, ``"arrow_go"`` ...) to :class:`SignalState`."""

HEADING_TYPES: tuple[AgentType, ...] = (AgentType.VEHICLE, AgentType.CYCLIST)
"""Agents whose heading follows their motion, used to find the heading unit (a pedestrian's
box heading is its body's, which often differs from where it walks)."""

HeadingUnit = Literal["rad", "deg"]

_MIN_SEPARATION = math.radians(10.0)
"""Only samples where the two readings of a heading differ by more than this can tell them apart."""
_CONTRAST = 3.0
"""The losing unit's median error must be at least this many times the winner's."""
_NUMBER = frozenset({int, float})


class WomdFormatError(DataFormatError):
    """A WOMD JSON file that cannot be read; the message names the file and the field."""


def _stem(path: Path) -> str:
    name = path.name
    for suffix in (".json.gz", ".json"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def scene_name(path: str | Path) -> str:
    """``"womd:<file name without .json.gz or .json>"``, e.g.
    ``"womd:tfrecord-00000-of-00150_238786b3cccc4a0e"``."""
    return f"womd:{_stem(Path(path))}"


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles (rad) wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(angle, dtype=np.float64), 2 * np.pi)


def _motion(
    valid: np.ndarray, velocity: np.ndarray | None, position: np.ndarray | None, dt: float, min_speed: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(A, T)`` direction of motion (rad) and a mask of the samples moving faster than ``min_speed``."""
    if velocity is not None:
        vel = np.asarray(velocity, dtype=np.float64)
        if vel.shape != (*valid.shape, 2):
            raise ValueError(f"velocity must have shape {(*valid.shape, 2)}, got {vel.shape}")
        moving = valid & (np.linalg.norm(vel, axis=-1) > min_speed)
        return np.arctan2(vel[..., 1], vel[..., 0]), moving
    if position is None:
        raise ValueError("heading_unit needs velocity or position")
    pos = np.asarray(position, dtype=np.float64)
    if pos.shape != (*valid.shape, 2):
        raise ValueError(f"position must have shape {(*valid.shape, 2)}, got {pos.shape}")
    # central differences over steps whose two neighbours are valid
    step = np.zeros_like(pos)
    step[:, 1:-1] = (pos[:, 2:] - pos[:, :-2]) / (2 * dt)
    both = np.zeros_like(valid)
    both[:, 1:-1] = valid[:, 2:] & valid[:, :-2] & valid[:, 1:-1]
    moving = both & (np.linalg.norm(step, axis=-1) > min_speed)
    return np.arctan2(step[..., 1], step[..., 0]), moving


def heading_unit(
    heading: np.ndarray,
    valid: np.ndarray,
    velocity: np.ndarray | None = None,
    position: np.ndarray | None = None,
    *,
    dt: float = STEP_S,
    min_speed: float = 2.0,
    agree_deg: float = 15.0,
    min_samples: int = 5,
) -> HeadingUnit:
    """Whether headings are radians or degrees, from how they agree with the direction of motion.

    Each valid sample of an agent moving faster than ``min_speed`` gives a direction of motion
    (from ``velocity``, else from central differences of ``position``). Its heading ``h`` is
    read both ways, as ``h`` rad and as ``h`` deg; only samples where the two readings differ by
    more than 10 degrees can tell the units apart (a heading near 0 is the same either way). Over
    those, the median absolute wrapped difference to the motion is computed for each reading;
    a unit is chosen when its median is below ``agree_deg`` and the other's is at least three
    times as large. Pass only agents whose heading follows their motion (vehicles, cyclists).

    Over the 219 scenes of ``shared/data/womd`` (vehicles and cyclists, defaults), the chosen
    unit's median is at most 7.6 deg, the other's at least 5.3 times larger and 14.7 deg, and the
    fewest telling samples in a scene is 6.

    Args:
        heading: ``(A, T)`` headings in the unknown unit, counter-clockwise from +x.
        valid: ``(A, T)`` True where the agent was observed.
        velocity: ``(A, T, 2)`` velocities (m/s), or None to use ``position``.
        position: ``(A, T, 2)`` positions (m), used when ``velocity`` is None.
        dt: time between steps (s), for speeds from positions.
        min_speed: slowest speed (m/s) whose direction of motion is trusted.
        agree_deg: the largest median difference (deg) at which a unit agrees with the motion.
        min_samples: fewest telling samples needed to decide.

    Shapes:
        heading, valid: ``(A, T)``; velocity, position: ``(A, T, 2)``.

    Returns:
        ``"rad"`` or ``"deg"``.

    Raises:
        ValueError: naming ``heading``, when there are fewer than ``min_samples`` telling
            samples or neither unit agrees with the motion clearly better than the other; or
            when the arrays have the wrong shapes.
    """
    valid = np.asarray(valid, dtype=bool)
    head = np.asarray(heading, dtype=np.float64)
    if valid.ndim != 2 or head.shape != valid.shape:
        raise ValueError(
            f"heading and valid must have the same shape (A, T), got {head.shape} and {valid.shape}"
        )
    direction, moving = _motion(valid, velocity, position, dt, min_speed)
    moving &= np.isfinite(head)
    h, m = head[moving], direction[moving]
    as_deg = np.radians(h)
    telling = np.abs(wrap_angle(h - as_deg)) > _MIN_SEPARATION
    count = int(telling.sum())
    if count < min_samples:
        raise ValueError(
            f"heading: cannot tell radians from degrees: {count} samples of agents moving faster than "
            f"{min_speed} m/s have headings whose two readings differ (need {min_samples})"
        )
    err = {
        "rad": float(np.degrees(np.median(np.abs(wrap_angle(h[telling] - m[telling]))))),
        "deg": float(np.degrees(np.median(np.abs(wrap_angle(as_deg[telling] - m[telling]))))),
    }
    best, other = sorted(err, key=err.__getitem__)
    detail = f"median difference to the direction of motion {err['rad']:.1f} deg read as rad, {err['deg']:.1f} deg read as deg, over {count} samples"
    if err[best] >= agree_deg or err[other] < _CONTRAST * err[best]:
        raise ValueError(f"heading: cannot tell radians from degrees: {detail}")
    logger.debug("heading unit %s: %s", best, detail)
    return best  # type: ignore[return-value]


# ---------------------------------------------------------------- parsing helpers


def _get(container: dict, key: str, field: str, path: Path) -> Any:
    if not isinstance(container, dict):
        raise WomdFormatError(path, field, f"expected a JSON object, got {type(container).__name__}")
    try:
        return container[key]
    except KeyError:
        raise WomdFormatError(path, f"{field}.{key}" if field else key, "missing") from None


def _list(value: Any, field: str, path: Path, length: int | None = None) -> list:
    if not isinstance(value, list):
        raise WomdFormatError(path, field, f"expected a list, got {type(value).__name__}")
    if length is not None and len(value) != length:
        raise WomdFormatError(path, field, f"has {len(value)} steps, expected {length} (ragged steps)")
    return value


def _floats(values: list, field: str, path: Path) -> np.ndarray:
    kinds = set(map(type, values))
    if not kinds <= _NUMBER:
        wrong = sorted(k.__name__ for k in kinds - _NUMBER)
        raise WomdFormatError(path, field, f"expected numbers, got {', '.join(wrong)}")
    try:
        return np.asarray(values, dtype=np.float64)
    except OverflowError:  # an integer beyond float64
        raise WomdFormatError(path, field, "has a number too large for a float") from None


def _xy(points: Any, field: str, path: Path, length: int | None = None) -> np.ndarray:
    """``(K, 2)`` from a list of ``{x, y[, z]}`` dicts."""
    points = _list(points, field, path, length)
    try:
        xs = [p["x"] for p in points]
        ys = [p["y"] for p in points]
    except KeyError as e:
        raise WomdFormatError(path, field, f"a point lacks {e.args[0]!r}") from None
    except TypeError:
        kinds = sorted({type(p).__name__ for p in points} - {"dict"})
        raise WomdFormatError(
            path, field, f"expected points as {{x, y}} objects, got {', '.join(kinds)}"
        ) from None
    return np.stack([_floats(xs, f"{field}.x", path), _floats(ys, f"{field}.y", path)], -1).reshape(-1, 2)


def _bools(values: Any, field: str, path: Path) -> np.ndarray:
    values = _list(values, field, path)
    if not all(v is True or v is False or (type(v) is int and v in (0, 1)) for v in values):
        raise WomdFormatError(path, field, "expected booleans")
    return np.asarray(values, dtype=bool)


def _size(obj: dict, key: str, field: str, path: Path) -> float:
    value = obj.get(key)
    if value is None:
        return math.nan
    if type(value) not in _NUMBER:
        raise WomdFormatError(path, f"{field}.{key}", f"expected a number, got {type(value).__name__}")
    try:
        size = float(value)
    except OverflowError:  # an integer beyond float64
        size = math.inf
    if math.isinf(size):  # NaN is the schema's "unknown", as for a missing size
        raise WomdFormatError(path, f"{field}.{key}", f"expected a finite size (m), got {value}")
    return size


def _index(value: Any, field: str, path: Path, num_agents: int) -> int:
    if type(value) is not int:
        raise WomdFormatError(path, field, f"expected an integer track index, got {value!r}")
    if not 0 <= value < num_agents:
        raise WomdFormatError(path, field, f"track index {value} is out of range [0, {num_agents})")
    return value


def _load(path: Path) -> dict:
    raw = path.read_bytes()
    try:
        if path.name.endswith(".gz"):
            raw = gzip.decompress(raw)
        data = json.loads(raw)
    except (OSError, EOFError, zlib.error) as e:
        raise WomdFormatError(path, "<file>", f"not a readable gzip file ({e})") from e
    except ValueError as e:  # json.JSONDecodeError, UnicodeDecodeError
        raise WomdFormatError(path, "<file>", f"not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise WomdFormatError(path, "<file>", f"expected a JSON object, got {type(data).__name__}")
    return data


# ---------------------------------------------------------------- map, tracks, lights


def _read_map(data: dict, frame: str, path: Path) -> MapData:
    roads = _list(_get(data, "roads", "", path), "roads", path)
    elements, classes, ids = [], [], []
    dropped: Counter[str] = Counter()
    for j, road in enumerate(roads):
        field = f"roads[{j}]"
        kind = _get(road, "type", field, path)
        cls = ROAD_TYPES.get(kind) if isinstance(kind, str) else None
        if cls is None:
            dropped[str(kind)] += 1
            continue
        points = _xy(_get(road, "geometry", field, path), f"{field}.geometry", path)
        if not np.isfinite(points).all():
            raise WomdFormatError(path, f"{field}.geometry", "contains NaN or infinite coordinates")
        if cls == ElementClass.PED_CROSSING:
            if len(np.unique(points, axis=0)) < 3:
                dropped[f"{kind} (fewer than 3 distinct points)"] += 1
                continue
            if not np.array_equal(points[0], points[-1]):
                points = np.concatenate([points, points[:1]])
        elif len(points) < 2:
            dropped[f"{kind} (fewer than 2 points)"] += 1
            continue
        elements.append(points)
        classes.append(cls)
        ids.append(str(road.get("id", j)))
    if dropped:
        logger.debug("%s: dropped roads %s", path.name, dict(dropped))
    return MapData(elements=elements, classes=classes, frame=frame, source=path.name, element_ids=ids)


def _read_objects(data: dict, path: Path) -> dict[str, Any]:
    """Per-object arrays with zeros at invalid steps; headings still in the file's unit."""
    objects = _list(_get(data, "objects", "", path), "objects", path)
    if not objects:
        raise WomdFormatError(path, "objects", "is empty: a scene needs at least one object")
    num_steps = None
    rows: dict[str, list] = {
        k: [] for k in ("position", "velocity", "heading", "valid", "size", "type", "id")
    }
    for i, obj in enumerate(objects):
        field = f"objects[{i}]"
        valid = _bools(_get(obj, "valid", field, path), f"{field}.valid", path)
        if num_steps is None:
            num_steps = len(valid)
        elif len(valid) != num_steps:
            raise WomdFormatError(
                path, f"{field}.valid", f"has {len(valid)} steps, objects[0] has {num_steps} (ragged steps)"
            )
        position = _xy(_get(obj, "position", field, path), f"{field}.position", path, num_steps)
        velocity = _xy(_get(obj, "velocity", field, path), f"{field}.velocity", path, num_steps)
        heading = _floats(
            _list(_get(obj, "heading", field, path), f"{field}.heading", path, num_steps),
            f"{field}.heading",
            path,
        )
        for name, value in (("position", position), ("velocity", velocity), ("heading", heading)):
            if not np.isfinite(value[valid]).all():
                raise WomdFormatError(path, f"{field}.{name}", "has NaN or infinite values at valid steps")
        kind = _get(obj, "type", field, path)
        rows["position"].append(np.where(valid[:, None], position, 0.0))
        rows["velocity"].append(np.where(valid[:, None], velocity, 0.0))
        rows["heading"].append(np.where(valid, heading, 0.0))
        rows["valid"].append(valid)
        rows["size"].append([_size(obj, k, field, path) for k in ("length", "width", "height")])
        rows["type"].append(
            OBJECT_TYPES.get(kind, AgentType.OTHER) if isinstance(kind, str) else AgentType.OTHER
        )
        rows["id"].append(str(obj.get("id", i)))
    return {
        "position": np.stack(rows["position"]),
        "velocity": np.stack(rows["velocity"]),
        "heading": np.stack(rows["heading"]),
        "valid": np.stack(rows["valid"]),
        "size": np.asarray(rows["size"], dtype=np.float64),
        "type": np.asarray(rows["type"], dtype=np.int64),
        "id": rows["id"],
    }


def _read_metadata(data: dict, num_agents: int, path: Path) -> tuple[int | None, tuple[int, ...]]:
    meta = data.get("metadata")
    if meta is None:
        return None, ()
    if not isinstance(meta, dict):
        raise WomdFormatError(path, "metadata", f"expected a JSON object, got {type(meta).__name__}")
    sdc = meta.get("sdc_track_index")
    ego = None if sdc is None else _index(sdc, "metadata.sdc_track_index", path, num_agents)
    to_predict = []
    for k, entry in enumerate(_list(meta.get("tracks_to_predict", []), "metadata.tracks_to_predict", path)):
        field = f"metadata.tracks_to_predict[{k}]"
        to_predict.append(
            _index(_get(entry, "track_index", field, path), f"{field}.track_index", path, num_agents)
        )
    if len(set(to_predict)) != len(to_predict):
        raise WomdFormatError(path, "metadata.tracks_to_predict", f"repeats a track index: {to_predict}")
    return ego, tuple(to_predict)


def _read_lights(data: dict, num_steps: int, path: Path) -> TrafficLights | None:
    lights = data.get("tl_states")
    if lights is None:
        return None
    if not isinstance(lights, dict):
        raise WomdFormatError(path, "tl_states", f"expected a JSON object, got {type(lights).__name__}")
    ids, states, stops = [], [], []
    for lane, entry in lights.items():
        field = f"tl_states[{lane}]"
        names = _list(_get(entry, "state", field, path), f"{field}.state", path)
        steps = _list(_get(entry, "time_index", field, path), f"{field}.time_index", path, len(names))
        xs = _floats(_list(_get(entry, "x", field, path), f"{field}.x", path, len(names)), f"{field}.x", path)
        ys = _floats(_list(_get(entry, "y", field, path), f"{field}.y", path, len(names)), f"{field}.y", path)
        if not names:
            logger.debug("%s: %s has no observations; skipped", path.name, field)
            continue
        unknown = sorted({str(s) for s in names if not isinstance(s, str) or s not in SIGNAL_STATES})
        if unknown:
            raise WomdFormatError(
                path, f"{field}.state", f"unknown states {unknown}; known: {sorted(SIGNAL_STATES)}"
            )
        if not all(type(t) is int and 0 <= t < num_steps for t in steps) or len(set(steps)) != len(steps):
            raise WomdFormatError(
                path,
                f"{field}.time_index",
                f"must hold distinct step indices in [0, {num_steps}), got {steps}",
            )
        for axis, values in (("x", xs), ("y", ys)):
            if not np.isfinite(values).all():
                raise WomdFormatError(path, f"{field}.{axis}", "has NaN or infinite stop-point coordinates")
        row = np.full(num_steps, SignalState.UNKNOWN, dtype=np.int64)
        row[steps] = [SIGNAL_STATES[s] for s in names]
        ids.append(str(lane))
        states.append(row)
        stops.append([np.median(xs), np.median(ys)])
    return TrafficLights(
        lane_ids=ids,
        state=np.asarray(states, dtype=np.int64).reshape(len(ids), num_steps),
        stop_point=np.asarray(stops, dtype=np.float64).reshape(len(ids), 2),
    )


def read_womd(path: str | Path, name: str | None = None) -> Scene:
    """Read a WOMD scene in GPUDrive / Nocturne JSON (gzipped or not).

    Args:
        path: a ``.json.gz`` or ``.json`` file.
        name: scene name; :func:`scene_name` of the path when None.

    Returns:
        A scene in the frame ``"womd:<scenario_id>"`` (the file name's stem where the file has
        no ``scenario_id``), with 0.1 s steps from 0, the ego and the tracks to predict from
        ``metadata`` (None and ``()`` without it), ``traffic_lights`` from ``tl_states``, and
        ``attributes["heading_unit"]`` the unit the file's headings were found in. Headings are
        in radians, wrapped to (-pi, pi].

    Raises:
        FileNotFoundError: the file does not exist.
        WomdFormatError: (a ``ValueError``) the file is not gzip or JSON, a key is missing, a
            value has the wrong type, per-step lists are ragged, coordinates are not finite, a
            signal state is unknown, or the heading unit cannot be told from the data.
    """
    path = Path(path)
    data = _load(path)
    scenario = data.get("scenario_id")
    frame = f"womd:{scenario if isinstance(scenario, str) and scenario else _stem(path)}"
    scene_map = _read_map(data, frame, path)
    obj = _read_objects(data, path)
    num_agents, num_steps = obj["valid"].shape
    ego, to_predict = _read_metadata(data, num_agents, path)
    lights = _read_lights(data, num_steps, path)

    rows = np.isin(obj["type"], [int(t) for t in HEADING_TYPES])
    try:
        unit = heading_unit(obj["heading"][rows], obj["valid"][rows], obj["velocity"][rows])
    except ValueError as e:
        raise WomdFormatError(path, "heading", str(e).removeprefix("heading: ")) from None
    logger.info("%s: heading unit %s", path.name, unit)
    raw = obj["heading"] if unit == "rad" else np.radians(obj["heading"])
    heading = np.where(obj["valid"], wrap_angle(raw), 0.0)
    try:
        tracks = Tracks(
            timestamps=np.arange(num_steps) * STEP_S,
            position=obj["position"],
            heading=heading,
            velocity=obj["velocity"],
            valid=obj["valid"],
            type=obj["type"],
            size=obj["size"],
            track_ids=obj["id"],
            frame=frame,
            ego=ego,
            to_predict=to_predict,
        )
    except (ValueError, TypeError) as e:
        raise WomdFormatError(path, "objects", str(e)) from e
    return Scene(
        map=scene_map,
        tracks=tracks,
        name=name or scene_name(path),
        traffic_lights=lights,
        attributes={"heading_unit": unit},
    )
