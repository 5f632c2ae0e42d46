"""nuScenes scenes in ScenarioNet's pickle format, read through a restricted unpickler.

A ScenarioNet file is a pickled dict: ``map_features[id] = {"type", "polyline", maybe "polygon"}``
and ``tracks[id] = {"type", "state": {position, heading, velocity, valid, length, width, height},
"metadata"}``, with ``metadata["sdc_id"]`` the ego track. Map types become element classes by
:data:`MAP_TYPES`; lane polylines store ``(x, y, heading)`` and only ``x, y`` are kept. nuScenes
files carry lanes and road lines only (no crossings or road edges), but the other ScenarioNet
types are mapped too so that Waymo- or nuPlan-derived files read the same way.

Pickle runs code on load. :class:`RestrictedUnpickler` admits only the numpy callables that
rebuild arrays and dtypes, inert builtins, and ``_codecs.encode`` (protocol 2 bytes); a file
asking for anything else (``os.system``, ``builtins.eval``, ``numpy.save`` ...) raises
:class:`pickle.UnpicklingError` naming it. The numpy callables are reached through stand-ins
that check each dtype's and array's pickled state first, because numpy's ``dtype.__setstate__``
crashes the interpreter on some malformed states; only numeric, string and object dtypes load.

:func:`read_scenarionet` raises :class:`~mapdiffusion.data.errors.DataFormatError` naming the file
and the field on bad input; a file that cannot be unpickled (corrupt, truncated, or refused by
the unpickler) raises :class:`UnreadablePickleError`, which is both that and an
``UnpicklingError``.
"""

from __future__ import annotations

import logging
import math
import pickle
import re
from collections import Counter
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from mapdiffusion.data.errors import (
    FILE_FIELD,
    DataFormatError,
    MissingFieldError,
    check_finite,
    describe,
)
from mapdiffusion.data.schema import AgentType, ElementClass, MapData, Scene, Tracks

logger = logging.getLogger(__name__)

_NUMPY_ALLOWED = frozenset(
    {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy._core.numeric", "_frombuffer"),
    }
)
_OTHER_ALLOWED = frozenset({("_codecs", "encode")})
_BUILTINS_ALLOWED = frozenset(
    {
        "bool",
        "int",
        "float",
        "complex",
        "str",
        "bytes",
        "bytearray",
        "list",
        "tuple",
        "dict",
        "set",
        "frozenset",
        "slice",
        "range",
    }
)


class _DtypeSpec:
    """Stands in for ``numpy.dtype`` while unpickling.

    A pickled dtype is ``dtype(code, align, copy)`` followed by ``__setstate__(state)``. The
    real ``dtype.__setstate__`` crashes the interpreter on some malformed states (a timedelta
    code with a float's state segfaults numpy 2.4), so the state is only read here, and the
    dtype is built by numpy's constructor from the code, byte order and item size.
    """

    def __init__(self, code: object, align: object = False, copy: object = True) -> None:
        if not isinstance(code, str):
            raise pickle.UnpicklingError(f"a pickled dtype must name its type by a string, got {code!r:.80}")
        try:
            self.dtype = np.dtype(code)
        except (TypeError, ValueError) as e:
            raise pickle.UnpicklingError(f"not a numpy dtype: {code!r:.80} ({e})") from None
        if self.dtype.kind in "mMV" or self.dtype.fields is not None or self.dtype.subdtype is not None:
            raise pickle.UnpicklingError(f"only numeric, string and object dtypes are allowed, got {code!r}")
        self.code = code

    def __setstate__(self, state: object) -> None:
        # (version, byte order, sub-array, names, fields, item size, alignment, flags[, metadata])
        if not (isinstance(state, tuple) and len(state) in (8, 9) and state[0] in (3, 4)):
            raise pickle.UnpicklingError(f"malformed dtype state {state!r:.200}")
        order, subarray, names, fields, size = state[1:6]
        if (
            subarray is not None
            or names is not None
            or fields is not None
            or order not in ("<", ">", "|", "=")
        ):
            raise pickle.UnpicklingError(f"only plain dtypes are allowed, got state {state!r:.200}")
        kind = self.dtype.kind
        if kind in "US":  # flexible: the item size (bytes) is in the state, not in the code
            if type(size) is not int or size <= 0 or (kind == "U" and size % 4):
                raise pickle.UnpicklingError(f"malformed {kind} dtype item size {size!r:.80}")
            dtype = np.dtype(f"{kind}{size // 4 if kind == 'U' else size}")
        else:
            dtype = np.dtype(self.code)
        self.dtype = dtype.newbyteorder(order) if order in "<>" and dtype.byteorder != "|" else dtype


class _CheckedArray(np.ndarray):
    """Stands in for ``numpy.ndarray`` while unpickling: its ``__setstate__`` accepts only a dtype
    built by :class:`_DtypeSpec`. :func:`restricted_load` turns every one into a plain ndarray."""

    def __setstate__(self, state: object) -> None:
        # (version, shape, dtype, is_fortran, raw data) or, in old pickles, the last four
        at = {5: 2, 4: 1}.get(len(state), -1) if isinstance(state, tuple) else -1
        if at < 0 or not isinstance(state[at], _DtypeSpec):
            raise pickle.UnpicklingError("malformed ndarray state")
        super().__setstate__((*state[:at], state[at].dtype, *state[at + 1 :]))


def _dtype_of(value: object) -> object:
    return value.dtype if isinstance(value, _DtypeSpec) else value


def _reconstruct(subtype: object, shape: object, typecode: object) -> np.ndarray:
    if subtype is not _CheckedArray:
        raise pickle.UnpicklingError("numpy _reconstruct may only build an ndarray")
    return _NUMPY_CALLABLES["_reconstruct"](subtype, shape, _dtype_of(typecode))


def _scalar(dtype: object, *args: object) -> object:
    if not isinstance(dtype, _DtypeSpec):
        raise pickle.UnpicklingError("a numpy scalar needs a pickled dtype")
    return _NUMPY_CALLABLES["scalar"](dtype.dtype, *args)


def _frombuffer(buffer: object, dtype: object, shape: object, order: object) -> np.ndarray:
    if not isinstance(dtype, _DtypeSpec):
        raise pickle.UnpicklingError("numpy _frombuffer needs a pickled dtype")
    return _NUMPY_CALLABLES["_frombuffer"](buffer, dtype.dtype, shape, order)


_numpy_core = np._core if hasattr(np, "_core") else np.core  # numpy 2 / numpy 1
_NUMPY_CALLABLES = {
    "_reconstruct": _numpy_core.multiarray._reconstruct,
    "scalar": _numpy_core.multiarray.scalar,
    "_frombuffer": _numpy_core.numeric._frombuffer,
}
_NUMPY_STAND_INS: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): _CheckedArray,
    ("numpy", "dtype"): _DtypeSpec,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "scalar"): _scalar,
    ("numpy._core.numeric", "_frombuffer"): _frombuffer,
}
assert set(_NUMPY_STAND_INS) == _NUMPY_ALLOWED


_ATOMS = frozenset({int, float, complex, bool, str, bytes, type(None)})


def _plain(obj: object, seen: dict[int, object]) -> object:
    """``obj`` with every stand-in replaced by the numpy object it stands for (shared references
    and cycles are kept)."""
    if type(obj) in _ATOMS or isinstance(obj, np.generic):
        return obj
    if type(obj) is tuple and all(type(item) in _ATOMS for item in obj):  # most of a scene: points
        return obj
    if isinstance(obj, _DtypeSpec):
        return obj.dtype
    key = id(obj)
    if key in seen:
        return seen[key]
    if isinstance(obj, _CheckedArray):
        seen[key] = out = obj.view(np.ndarray)
        if out.dtype == object:
            for index, item in enumerate(out.flat):
                out.flat[index] = _plain(item, seen)
        return out
    seen[key] = obj
    if isinstance(obj, list):
        obj[:] = [item if type(item) in _ATOMS else _plain(item, seen) for item in obj]
    elif isinstance(obj, dict):
        items = [(_plain(k, seen), v if type(v) in _ATOMS else _plain(v, seen)) for k, v in obj.items()]
        obj.clear()
        obj.update(items)
    elif isinstance(obj, tuple | set | frozenset):
        items = [item if type(item) in _ATOMS else _plain(item, seen) for item in obj]
        if any(new is not old for new, old in zip(items, obj, strict=True)):
            seen[key] = obj = type(obj)(items)
    return obj


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that can build numpy arrays and plain containers and nothing else.

    ``numpy.core.*`` (numpy 1 names) are read as ``numpy._core.*``. Allowing all of numpy or all
    of builtins would not be safe: ``numpy.save``/``numpy.load`` touch files and
    ``builtins.eval``/``getattr`` run code, so only the reconstruction callables are admitted,
    and those through stand-ins that check the dtype and array states before numpy sees them
    (numpy's own ``dtype.__setstate__`` can crash on a malformed state). Use
    :func:`restricted_load`, which also turns the stand-ins back into numpy objects.
    """

    def find_class(self, module: str, name: str) -> Any:
        canonical = re.sub(r"^numpy\.core(?=\.|$)", "numpy._core", module)
        if (canonical, name) in _NUMPY_ALLOWED:
            return _NUMPY_STAND_INS[canonical, name]
        # protocol-2 pickles rebuild bytes with _codecs.encode, which only turns str into bytes
        builtin = module in ("builtins", "__builtin__")  # the latter in protocol < 3
        if (builtin and name in _BUILTINS_ALLOWED) or (module, name) in _OTHER_ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"refusing to unpickle {module}.{name}: only numpy arrays/dtypes and plain builtin "
            "containers are allowed in ScenarioNet files"
        )


class UnreadablePickleError(DataFormatError, pickle.UnpicklingError):
    """A ScenarioNet file that cannot be unpickled: corrupt, truncated, or asking for a callable
    the :class:`RestrictedUnpickler` refuses."""


def restricted_load(file: BinaryIO) -> Any:
    """``pickle.load`` through :class:`RestrictedUnpickler`.

    Raises:
        pickle.UnpicklingError: the pickle references a class or function that is not allowed,
            or a dtype or array state that is not a plain one.
    """
    return _plain(RestrictedUnpickler(file).load(), {})


MAP_TYPES: dict[str, ElementClass] = {
    "LANE_SURFACE_STREET": ElementClass.CENTERLINE,
    "LANE_SURFACE_UNSTRUCTURE": ElementClass.CENTERLINE,
    "LANE_UNKNOWN": ElementClass.CENTERLINE,
    "ROAD_EDGE_BOUNDARY": ElementClass.BOUNDARY,
    "ROAD_EDGE_MEDIAN": ElementClass.BOUNDARY,
    "ROAD_EDGE_SIDEWALK": ElementClass.BOUNDARY,
    "ROAD_EDGE_UNKNOWN": ElementClass.BOUNDARY,
    "BOUNDARY_LINE": ElementClass.BOUNDARY,
    "CROSSWALK": ElementClass.PED_CROSSING,
}
"""ScenarioNet map types to classes; every ``ROAD_LINE_*`` is a DIVIDER. Anything else
(``LANE_BIKE_LANE``, ``STOP_SIGN``, ``SPEED_BUMP``, ``DRIVEWAY`` ...) is skipped and counted in
the debug log."""

TRACK_TYPES: dict[str, AgentType] = {
    "VEHICLE": AgentType.VEHICLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "CYCLIST": AgentType.CYCLIST,
    "TRAFFIC_CONE": AgentType.STATIC,
    "TRAFFIC_BARRIER": AgentType.STATIC,
    "TRAFFIC_OBJECT": AgentType.STATIC,
}
"""ScenarioNet track types; anything else is OTHER."""


def element_class(map_type: str) -> ElementClass | None:
    """The class of a ScenarioNet map type, or None when it is not a map element we keep."""
    if map_type.startswith("ROAD_LINE_"):
        return ElementClass.DIVIDER
    return MAP_TYPES.get(map_type)


def _dict(value: object, field: str, path: Path) -> dict:
    if not isinstance(value, dict):
        raise DataFormatError(path, field, f"expected a dict, got {type(value).__name__}")
    return value


def _member(container: dict, key: str, field: str, path: Path) -> object:
    try:
        return container[key]
    except KeyError:
        raise MissingFieldError(path, f"{field}.{key}", "missing") from None


def _numbers(value: object, field: str, path: Path) -> np.ndarray:
    """``value`` as a float64 array."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as e:  # strings, ragged lists, dicts, huge ints
        raise DataFormatError(path, field, f"expected an array of numbers ({describe(e)})") from None


def _points(value: object, field: str, path: Path) -> np.ndarray:
    """``(K, 2)`` from ``(K, D >= 2)`` points (an empty array for no points), all finite."""
    points = _numbers(value, field, path)
    if points.size == 0:
        return points.reshape(0, 2)
    if points.ndim != 2 or points.shape[1] < 2:
        raise DataFormatError(path, field, f"expected points of shape (K, 2) or (K, 3), got {points.shape}")
    check_finite(points[:, :2], path, field)
    return points[:, :2]


def _per_step(state: dict, key: str, field: str, path: Path, num_steps: int, dims: int = 0) -> np.ndarray:
    """``state[key]`` as ``(T,)`` (``dims`` 0: any shape of T values) or ``(T, dims)`` (from ``(T, >= dims)``)."""
    name = f"{field}.{key}"
    values = _numbers(_member(state, key, field, path), name, path)
    if dims == 0 and values.size == num_steps:
        return values.reshape(-1)
    if dims and values.ndim == 2 and len(values) == num_steps and values.shape[1] >= dims:
        return values[:, :dims]
    expected = f"({num_steps},)" if dims == 0 else f"({num_steps}, {dims})"
    raise DataFormatError(
        path, name, f"expected shape {expected} (the scenario has {num_steps} steps), got {values.shape}"
    )


def _map_from_features(features: object, frame: str, path: Path) -> MapData:
    elements, classes, ids = [], [], []
    skipped: Counter[str] = Counter()
    for fid, feature in _dict(features, "map_features", path).items():
        field = f"map_features[{fid}]"
        feature = _dict(feature, field, path)
        cls = element_class(str(feature.get("type", "")))
        if cls is None:
            skipped[str(feature.get("type"))] += 1
            continue
        if cls == ElementClass.PED_CROSSING and "polygon" in feature:
            points = _points(feature["polygon"], f"{field}.polygon", path)
            if len(points) and not np.array_equal(points[0], points[-1]):
                points = np.concatenate([points, points[:1]])
        else:
            points = _points(_member(feature, "polyline", field, path), f"{field}.polyline", path)
        if len(points) < 2:
            skipped[f"{feature.get('type')} (fewer than 2 points)"] += 1
            continue
        elements.append(points)
        classes.append(cls)
        ids.append(str(fid))
    if skipped:
        logger.debug("%s: skipped map features %s", path.name, dict(skipped))
    return MapData(elements=elements, classes=classes, frame=frame, source=path.name, element_ids=ids)


def _tracks_from_dict(tracks: object, sdc_id: str, timestamps: np.ndarray, frame: str, path: Path) -> Tracks:
    ids = list(_dict(tracks, "tracks", path))
    num_steps = len(timestamps)
    shape = (len(ids), num_steps)
    position, velocity = np.zeros((*shape, 2)), np.zeros((*shape, 2))
    heading, valid = np.zeros(shape), np.zeros(shape, dtype=bool)
    size = np.full((len(ids), 3), np.nan)
    types = np.zeros(len(ids), dtype=np.int64)
    for k, tid in enumerate(ids):
        field = f"tracks[{tid}]"
        track = _dict(tracks[tid], field, path)
        state = _dict(_member(track, "state", field, path), f"{field}.state", path)
        field = f"{field}.state"
        ok = _numbers(_member(state, "valid", field, path), f"{field}.valid", path).reshape(-1).astype(bool)
        if len(ok) != num_steps:
            raise DataFormatError(
                path, f"{field}.valid", f"track {tid!r} has {len(ok)} steps, the scenario has {num_steps}"
            )
        arrays = {
            "position": _per_step(state, "position", field, path, num_steps, 2),
            "velocity": _per_step(state, "velocity", field, path, num_steps, 2),
            "heading": _per_step(state, "heading", field, path, num_steps),
        }
        for name, values in arrays.items():
            check_finite(values, path, f"{field}.{name}", ok)
        valid[k] = ok
        position[k] = np.where(ok[:, None], arrays["position"], 0.0)
        velocity[k] = np.where(ok[:, None], arrays["velocity"], 0.0)
        heading[k] = np.where(ok, arrays["heading"], 0.0)
        if ok.any():
            for d, dim in enumerate(("length", "width", "height")):
                values = _per_step(state, dim, field, path, num_steps)[ok]
                if np.isinf(values).any():
                    raise DataFormatError(path, f"{field}.{dim}", "has infinite values at valid steps")
                size[k, d] = np.median(values)
        types[k] = TRACK_TYPES.get(str(track.get("type")), AgentType.OTHER)
    return Tracks(
        timestamps=timestamps,
        position=position,
        heading=heading,
        velocity=velocity,
        valid=valid,
        type=types,
        size=size,
        track_ids=ids,
        frame=frame,
        ego=ids.index(sdc_id) if sdc_id in ids else None,
    )


def _timestamps(data: dict, meta: dict, path: Path) -> np.ndarray:
    """``metadata.ts``, or ``length`` steps at ``metadata.sample_rate`` (s) where there is none."""
    if "ts" in meta:
        timestamps = _numbers(meta["ts"], "metadata.ts", path)
        if timestamps.ndim != 1:
            raise DataFormatError(path, "metadata.ts", f"expected shape (T,), got {timestamps.shape}")
        check_finite(timestamps, path, "metadata.ts")
        if not (np.diff(timestamps) > 0).all():
            raise DataFormatError(path, "metadata.ts", "must be strictly increasing")
        return timestamps
    length, rate = data.get("length"), meta.get("sample_rate", 0.1)
    if length is None:
        raise MissingFieldError(path, "metadata.ts", "missing, and the scenario has no 'length'")
    if not isinstance(length, int | np.integer) or isinstance(length, bool) or length < 0:
        raise DataFormatError(path, "length", f"expected a step count, got {length!r}")
    if not isinstance(rate, int | float | np.number) or isinstance(rate, bool) or not 0 < rate < math.inf:
        raise DataFormatError(path, "metadata.sample_rate", f"expected a positive step (s), got {rate!r}")
    return np.arange(int(length)) * float(rate)


def scene_name(path: str | Path) -> str:
    """``"nuscenes:0061"`` for ``sd_nuscenes_v1.0-mini_scene-0061.pkl``; the file stem otherwise."""
    stem = Path(path).stem
    match = re.search(r"scene-([0-9A-Za-z]+)$", stem)
    return f"nuscenes:{match.group(1) if match else stem}"


def read_scenarionet(path: str | Path, name: str | None = None) -> Scene:
    """Read a ScenarioNet ``.pkl`` scene (map and tracks) in its global map frame.

    Args:
        path: the pickle file.
        name: scene name; :func:`scene_name` of the path when None.

    Returns:
        A scene in the frame ``"<dataset>:global:<map>"``, such as
        ``"nuscenes:global:boston-seaport"``.

    Raises:
        FileNotFoundError: the file does not exist.
        UnreadablePickleError: (a ``DataFormatError`` and a ``pickle.UnpicklingError``) the file
            is not a readable pickle, or references anything but numpy arrays and builtins.
        DataFormatError: (a ``ValueError``) the file is not a ScenarioNet scenario dict, or a
            field is missing, of the wrong type or shape, or not finite where valid.
    """
    path = Path(path)
    with open(path, "rb") as f:
        try:
            data = restricted_load(f)
        except Exception as e:  # unpickling bad bytes can raise almost anything (see the pickle docs)
            raise UnreadablePickleError(path, FILE_FIELD, f"not a readable pickle ({describe(e)})") from e
    if not isinstance(data, dict):
        raise DataFormatError(
            path, FILE_FIELD, f"not a ScenarioNet scenario: expected a dict, got {type(data).__name__}"
        )
    for key in ("map_features", "tracks", "metadata"):
        if key not in data:
            raise MissingFieldError(
                path,
                key,
                "missing: not a ScenarioNet scenario, which has 'map_features', 'tracks' and 'metadata'",
            )
    meta = _dict(data["metadata"], "metadata", path)
    frame = f"{meta.get('dataset', 'scenarionet')}:global:{meta.get('map', 'unknown')}"
    timestamps = _timestamps(data, meta, path)
    scene_map = _map_from_features(data["map_features"], frame, path)
    try:
        tracks = _tracks_from_dict(data["tracks"], str(meta.get("sdc_id")), timestamps, frame, path)
    except DataFormatError:
        raise
    except ValueError as e:  # what the checks leave to the schema: ids that repeat as strings (1, "1")
        raise DataFormatError(path, "tracks", str(e)) from e
    return Scene(map=scene_map, tracks=tracks, name=name or scene_name(path))
