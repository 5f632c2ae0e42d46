"""Argoverse 2 tracks: motion-forecasting ``scenario_*.parquet`` and sensor-log cuboids.

Sensor logs store cuboids in the ego frame (``annotations.feather``) and the ego pose in the city
frame (``city_SE3_egovehicle.feather``); rows are joined on ``timestamp_ns`` and composed into
city-frame positions and yaws, and velocities come from finite differences. Both readers need
pyarrow (``pip install 'mapdiffusion[data]'``), imported on first use.

Every row is an observation, so every number the readers use must be finite and no cell may be
null; bad input raises :class:`~mapdiffusion.data.errors.DataFormatError` naming the file and the
column.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from mapdiffusion._optional import require
from mapdiffusion.data.errors import FILE_FIELD, DataFormatError, MissingFieldError, check_finite
from mapdiffusion.data.schema import AgentType, Tracks

logger = logging.getLogger(__name__)

CITY_CODES = {
    "austin": "ATX",
    "dearborn": "DTW",
    "miami": "MIA",
    "palo-alto": "PAO",
    "pittsburgh": "PIT",
    "washington-dc": "WDC",
}
"""Forecasting ``city`` names to the three-letter codes used in sensor-log map file names."""
EGO_SIZE_M = (4.877, 2.0, 1.473)
"""Length, width, height (m) of the Argoverse 2 ego vehicle, used for the ego track."""

SENSOR_CATEGORIES: dict[str, AgentType] = {
    **dict.fromkeys(
        [
            "REGULAR_VEHICLE",
            "LARGE_VEHICLE",
            "BOX_TRUCK",
            "TRUCK",
            "TRUCK_CAB",
            "VEHICULAR_TRAILER",
            "RAILED_VEHICLE",
            "EGO_VEHICLE",
        ],
        AgentType.VEHICLE,
    ),
    **dict.fromkeys(["BUS", "SCHOOL_BUS", "ARTICULATED_BUS"], AgentType.BUS),
    **dict.fromkeys(["PEDESTRIAN", "OFFICIAL_SIGNALER"], AgentType.PEDESTRIAN),
    **dict.fromkeys(["BICYCLIST", "BICYCLE", "WHEELED_RIDER"], AgentType.CYCLIST),
    **dict.fromkeys(["MOTORCYCLIST", "MOTORCYCLE"], AgentType.MOTORCYCLIST),
    **dict.fromkeys(
        [
            "BOLLARD",
            "CONSTRUCTION_CONE",
            "CONSTRUCTION_BARREL",
            "SIGN",
            "STOP_SIGN",
            "MOBILE_PEDESTRIAN_CROSSING_SIGN",
            "MESSAGE_BOARD_TRAILER",
            "TRAFFIC_LIGHT_TRAILER",
        ],
        AgentType.STATIC,
    ),
}
"""Sensor-dataset cuboid categories; anything else (DOG, STROLLER, ...) is OTHER."""
FORECASTING_TYPES: dict[str, AgentType] = {
    "vehicle": AgentType.VEHICLE,
    "bus": AgentType.BUS,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST,
    "motorcyclist": AgentType.MOTORCYCLIST,
    "riderless_bicycle": AgentType.STATIC,
    "static": AgentType.STATIC,
    "construction": AgentType.STATIC,
}
"""Forecasting ``object_type`` values; anything else (background, unknown) is OTHER."""


def finite_difference_velocity(position: np.ndarray, valid: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
    """Velocities from positions: central differences where both neighbours are valid,
    one-sided where only one is, zero for isolated observations.

    Shapes:
        position: ``(A, T, 2)`` (m); valid: ``(A, T)``; timestamps: ``(T,)`` (s);
        returns ``(A, T, 2)`` (m/s).
    """
    velocity = np.zeros_like(position, dtype=np.float64)
    if position.shape[1] < 2:
        return velocity
    dt = np.diff(timestamps)
    step_ok = valid[:, :-1] & valid[:, 1:]
    step_v = np.diff(position, axis=1) / dt[None, :, None]
    prev_ok = np.pad(step_ok, ((0, 0), (1, 0)))
    next_ok = np.pad(step_ok, ((0, 0), (0, 1)))
    prev_v = np.pad(step_v, ((0, 0), (1, 0), (0, 0)))
    next_v = np.pad(step_v, ((0, 0), (0, 1), (0, 0)))
    both = prev_ok & next_ok
    span = np.concatenate([[np.inf], timestamps[2:] - timestamps[:-2], [np.inf]])
    central = np.zeros_like(velocity)
    central[:, 1:-1] = (position[:, 2:] - position[:, :-2]) / span[None, 1:-1, None]
    velocity = np.where(both[..., None], central, velocity)
    velocity = np.where((prev_ok & ~next_ok)[..., None], prev_v, velocity)
    velocity = np.where((next_ok & ~prev_ok)[..., None], next_v, velocity)
    return velocity


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` unit quaternions ``(w, x, y, z)`` to ``(..., 3, 3)`` rotation matrices."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _read_table(path: Path, columns: dict[str, str]) -> dict[str, np.ndarray]:
    """The columns of a parquet or feather table as numpy arrays.

    Args:
        path: the file.
        columns: name -> ``"number"`` (an integer or float column, read as finite float64),
            ``"integer"`` (int64) or ``"any"`` (read as str).

    Raises:
        FileNotFoundError: the file does not exist.
        DataFormatError: the file is not a readable table, has no rows, lacks a column, or a
            column has nulls, the wrong type or non-finite numbers.
    """
    pa = require("pyarrow", "data")
    reader = require("pyarrow.parquet" if path.suffix == ".parquet" else "pyarrow.feather", "data")
    try:
        table = reader.read_table(path)
        # buffers checked against each other (offsets in bounds, UTF-8): a corrupt file that
        # still parses would otherwise crash the process when a column is converted
        table.validate(full=True)
        names = table.column_names  # decoded here: a corrupt name fails here
    except FileNotFoundError:
        raise
    except (pa.ArrowException, OSError, ValueError) as e:  # ArrowInvalid, ArrowIOError, UnicodeDecodeError
        raise DataFormatError(path, FILE_FIELD, f"not a readable {path.suffix[1:]} table ({e})") from e
    missing = [c for c in columns if c not in names]
    if missing:
        raise MissingFieldError(
            path, missing[0], f"missing: {path.name} lacks columns {missing}; it has {names}"
        )
    if table.num_rows == 0:
        raise DataFormatError(path, FILE_FIELD, "has no rows")
    out = {}
    for name, kind in columns.items():
        column = table.column(name)
        if kind == "any":
            if pa.types.is_nested(column.type):
                raise DataFormatError(path, name, f"expected a column of scalars, got {column.type}")
        elif not (pa.types.is_integer(column.type) or kind == "number" and pa.types.is_floating(column.type)):
            expected = "an integer" if kind == "integer" else "a numeric"
            raise DataFormatError(path, name, f"expected {expected} column, got {column.type}")
        if column.null_count:
            raise DataFormatError(path, name, f"has {column.null_count} null cells")
        try:
            values = column.to_numpy(zero_copy_only=False)
        except (pa.ArrowException, UnicodeDecodeError) as e:  # e.g. strings that are not UTF-8
            raise DataFormatError(path, name, f"cannot be read ({e})") from e
        if kind == "number":
            values = values.astype(np.float64)
            check_finite(values, path, name)
        out[name] = values.astype(np.int64 if kind == "integer" else np.float64 if kind == "number" else str)
    return out


def _tracks(path: Path, **fields) -> Tracks:
    try:
        return Tracks(**fields)
    except ValueError as e:  # left over after the column checks, e.g. a position overflowing to inf
        raise DataFormatError(path, "<tracks>", str(e)) from e


def read_av2_sensor_tracks(log_dir: str | Path, frame: str) -> Tracks:
    """Cuboid tracks of a sensor log in the city frame, with the ego as a track.

    Reads ``annotations.feather`` (cuboids in the ego frame) or ``annotations_with_ego.feather``
    (the same plus ``EGO_VEHICLE`` rows at the ego origin), joins each row on ``timestamp_ns``
    with ``city_SE3_egovehicle.feather`` and composes the poses. Velocities are finite
    differences over valid consecutive annotation steps.

    Args:
        log_dir: the log folder.
        frame: the frame name to record, normally the map's.

    Raises:
        FileNotFoundError: the annotation or pose file is missing.
        DataFormatError: (a ``ValueError``) an annotation timestamp has no ego pose, a quaternion
            is zero, or a table is unreadable or lacks, nulls or mistypes a column.
    """
    log_dir = Path(log_dir)
    ann_path = next(
        (
            log_dir / n
            for n in ("annotations.feather", "annotations_with_ego.feather")
            if (log_dir / n).exists()
        ),
        None,
    )
    if ann_path is None:
        raise FileNotFoundError(f"no annotations.feather or annotations_with_ego.feather in {log_dir}")
    pose_cols = {
        "timestamp_ns": "integer",
        **dict.fromkeys(["qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"], "number"),
    }
    ann_cols = {
        **pose_cols,
        "track_uuid": "any",
        "category": "any",
        **dict.fromkeys(["length_m", "width_m", "height_m"], "number"),
    }
    ann = _read_table(ann_path, ann_cols)
    ego_path = log_dir / "city_SE3_egovehicle.feather"
    ego = _read_table(ego_path, pose_cols)
    for table, table_path in ((ann, ann_path), (ego, ego_path)):
        norm = np.linalg.norm(np.stack([table[k] for k in ("qw", "qx", "qy", "qz")], -1), axis=-1)
        if not (norm > 0).all():
            row = int(np.argmin(norm > 0))
            raise DataFormatError(table_path, "qw", f"the quaternion (qw, qx, qy, qz) of row {row} is zero")

    times = np.unique(ann["timestamp_ns"])
    order = np.argsort(ego["timestamp_ns"])
    ego_ts = ego["timestamp_ns"][order]
    pose_idx = np.clip(np.searchsorted(ego_ts, times), 0, len(ego_ts) - 1)
    if not np.array_equal(ego_ts[pose_idx], times):
        missing = int((ego_ts[pose_idx] != times).sum())
        raise DataFormatError(
            ann_path, "timestamp_ns", f"{missing} annotation timestamps of {log_dir.name} have no ego pose"
        )
    pose_idx = order[pose_idx]
    ego_rot = _quat_to_matrix(np.stack([ego[k][pose_idx] for k in ("qw", "qx", "qy", "qz")], -1))
    ego_t = np.stack([ego[k][pose_idx] for k in ("tx_m", "ty_m", "tz_m")], -1)

    categories = ann["category"].astype(str)
    has_ego = bool((categories == "EGO_VEHICLE").any())
    ids, first = np.unique(ann["track_uuid"].astype(str), return_index=True)
    ids = ids[np.argsort(first)]
    agent = {tid: k for k, tid in enumerate(ids)}
    a_idx = np.array([agent[t] for t in ann["track_uuid"].astype(str)])
    t_idx = np.searchsorted(times, ann["timestamp_ns"])
    num_agents, num_steps = len(ids) + (0 if has_ego else 1), len(times)

    rot = _quat_to_matrix(np.stack([ann[k] for k in ("qw", "qx", "qy", "qz")], -1))
    city_rot = ego_rot[t_idx] @ rot
    local = np.stack([ann[k] for k in ("tx_m", "ty_m", "tz_m")], -1)
    city_t = np.einsum("nij,nj->ni", ego_rot[t_idx], local) + ego_t[t_idx]

    position = np.zeros((num_agents, num_steps, 2))
    heading = np.zeros((num_agents, num_steps))
    valid = np.zeros((num_agents, num_steps), dtype=bool)
    if len(np.unique(a_idx * num_steps + t_idx)) != len(a_idx):
        logger.warning("%s has repeated (track, timestamp) rows; the last one is kept", ann_path)
    position[a_idx, t_idx] = city_t[:, :2]
    heading[a_idx, t_idx] = np.arctan2(city_rot[:, 1, 0], city_rot[:, 0, 0])
    valid[a_idx, t_idx] = True
    dims = np.stack([ann["length_m"], ann["width_m"], ann["height_m"]], -1)
    size = np.zeros((len(ids), 3))
    for k in range(len(ids)):
        size[k] = np.median(dims[a_idx == k], axis=0)
    types = np.zeros(len(ids), dtype=np.int64)
    for k, cat in zip(a_idx, categories, strict=True):
        types[k] = SENSOR_CATEGORIES.get(cat, AgentType.OTHER)
    track_ids = list(ids)
    if has_ego:
        ego_index = agent[str(ann["track_uuid"][np.argmax(categories == "EGO_VEHICLE")])]
    else:
        ego_index = len(ids)
        position[ego_index] = ego_t[:, :2]
        heading[ego_index] = np.arctan2(ego_rot[:, 1, 0], ego_rot[:, 0, 0])
        valid[ego_index] = True
        size = np.concatenate([size, [EGO_SIZE_M]])
        types = np.concatenate([types, [AgentType.VEHICLE]])
        track_ids.append("ego")
    seconds = (times - times[0]) * 1e-9
    return _tracks(
        ann_path,
        timestamps=seconds,
        position=position,
        heading=heading,
        velocity=finite_difference_velocity(position, valid, seconds),
        valid=valid,
        type=types,
        size=size,
        track_ids=track_ids,
        frame=frame,
        ego=ego_index,
    )


def read_av2_forecasting_tracks(path: str | Path, frame: str | None = None) -> Tracks:
    """Tracks of a motion-forecasting ``scenario_*.parquet``; the ``AV`` track is the ego.

    Args:
        path: the parquet file.
        frame: frame name to record; ``"av2:city:<CITY>"`` from the ``city`` column when None.

    Returns:
        Tracks on ``num_timestamps`` steps; sizes are NaN (the format stores none).

    Raises:
        FileNotFoundError: the file does not exist.
        DataFormatError: (a ``ValueError``) the table is unreadable or lacks, nulls or mistypes a
            column, ``num_timestamps`` differs between rows or exceeds the number of rows, a
            ``timestep`` is outside ``[0, num_timestamps)`` or the time span is not positive.
    """
    path = Path(path)
    cols = {
        "track_id": "any",
        "object_type": "any",
        "timestep": "integer",
        **dict.fromkeys(["position_x", "position_y", "heading", "velocity_x", "velocity_y"], "number"),
        "num_timestamps": "integer",
        "start_timestamp": "number",
        "end_timestamp": "number",
        "city": "any",
    }
    t = _read_table(path, cols)
    num_steps = int(t["num_timestamps"][0])
    if num_steps < 1 or (t["num_timestamps"] != num_steps).any():
        counts = sorted(set(t["num_timestamps"].tolist()))
        raise DataFormatError(
            path, "num_timestamps", f"must be one positive count in every row, got {counts}"
        )
    if num_steps > len(t["timestep"]):  # the AV is observed at every step: a row per step at least
        raise DataFormatError(
            path, "num_timestamps", f"is {num_steps}, more than the table's {len(t['timestep'])} rows"
        )
    outside = t["timestep"][(t["timestep"] < 0) | (t["timestep"] >= num_steps)]
    if len(outside):
        raise DataFormatError(
            path,
            "timestep",
            f"must lie in [0, {num_steps}), got {len(outside)} outside, such as {outside[0]}",
        )
    dt = (float(t["end_timestamp"][0]) - float(t["start_timestamp"][0])) * 1e-9 / max(num_steps - 1, 1)
    if num_steps > 1 and not dt > 0:
        raise DataFormatError(path, "end_timestamp", f"must come after start_timestamp, got a step of {dt} s")
    track_col = t["track_id"].astype(str)
    ids, first = np.unique(track_col, return_index=True)
    ids = ids[np.argsort(first)]
    agent = {tid: k for k, tid in enumerate(ids)}
    a_idx = np.array([agent[x] for x in track_col])
    t_idx = t["timestep"].astype(np.int64)
    shape = (len(ids), num_steps)
    position, velocity = np.zeros((*shape, 2)), np.zeros((*shape, 2))
    heading, valid = np.zeros(shape), np.zeros(shape, dtype=bool)
    position[a_idx, t_idx] = np.stack([t["position_x"], t["position_y"]], -1)
    velocity[a_idx, t_idx] = np.stack([t["velocity_x"], t["velocity_y"]], -1)
    heading[a_idx, t_idx] = t["heading"]
    valid[a_idx, t_idx] = True
    types = np.zeros(len(ids), dtype=np.int64)
    for k, kind in zip(a_idx, t["object_type"].astype(str), strict=True):
        types[k] = FORECASTING_TYPES.get(kind, AgentType.OTHER)
    city = CITY_CODES.get(str(t["city"][0]), str(t["city"][0]))
    return _tracks(
        path,
        timestamps=np.arange(num_steps) * dt,
        position=position,
        heading=heading,
        velocity=velocity,
        valid=valid,
        type=types,
        size=np.full((len(ids), 2), np.nan),
        track_ids=list(ids),
        frame=frame or f"av2:city:{city}",
        ego=agent.get("AV"),
    )
