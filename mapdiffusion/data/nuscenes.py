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
:class:`pickle.UnpicklingError` naming it.
"""

from __future__ import annotations

import logging
import pickle
import re
from collections import Counter
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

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


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that can build numpy arrays and plain containers and nothing else.

    ``numpy.core.*`` (numpy 1 names) are read as ``numpy._core.*``. Allowing all of numpy or all
    of builtins would not be safe: ``numpy.save``/``numpy.load`` touch files and
    ``builtins.eval``/``getattr`` run code, so only the reconstruction callables are admitted.
    """

    def find_class(self, module: str, name: str) -> Any:
        canonical = re.sub(r"^numpy\.core(?=\.|$)", "numpy._core", module)
        if (canonical, name) in _NUMPY_ALLOWED:
            local = canonical if hasattr(np, "_core") else canonical.replace("numpy._core", "numpy.core")
            return super().find_class(local, name)
        # protocol-2 pickles rebuild bytes with _codecs.encode, which only turns str into bytes
        builtin = module in ("builtins", "__builtin__")  # the latter in protocol < 3
        if (builtin and name in _BUILTINS_ALLOWED) or (module, name) in _OTHER_ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"refusing to unpickle {module}.{name}: only numpy arrays/dtypes and plain builtin "
            "containers are allowed in ScenarioNet files"
        )


def restricted_load(file: BinaryIO) -> Any:
    """``pickle.load`` through :class:`RestrictedUnpickler`.

    Raises:
        pickle.UnpicklingError: the pickle references a class or function that is not allowed.
    """
    return RestrictedUnpickler(file).load()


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


def _map_from_features(features: dict, frame: str, source: str) -> MapData:
    elements, classes, ids = [], [], []
    skipped: Counter[str] = Counter()
    for fid, feature in features.items():
        cls = element_class(str(feature.get("type", "")))
        if cls is None:
            skipped[str(feature.get("type"))] += 1
            continue
        if cls == ElementClass.PED_CROSSING and "polygon" in feature:
            points = np.asarray(feature["polygon"], dtype=np.float64)[:, :2]
            if not np.array_equal(points[0], points[-1]):
                points = np.concatenate([points, points[:1]])
        else:
            points = np.asarray(feature["polyline"], dtype=np.float64)
            points = points[:, :2] if points.ndim == 2 else points.reshape(0, 2)
        if len(points) < 2:
            skipped[f"{feature.get('type')} (fewer than 2 points)"] += 1
            continue
        elements.append(points)
        classes.append(cls)
        ids.append(str(fid))
    if skipped:
        logger.debug("%s: skipped map features %s", source, dict(skipped))
    return MapData(elements=elements, classes=classes, frame=frame, source=source, element_ids=ids)


def _tracks_from_dict(tracks: dict, sdc_id: str, timestamps: np.ndarray, frame: str) -> Tracks:
    ids = list(tracks)
    num_steps = len(timestamps)
    shape = (len(ids), num_steps)
    position, velocity = np.zeros((*shape, 2)), np.zeros((*shape, 2))
    heading, valid = np.zeros(shape), np.zeros(shape, dtype=bool)
    size = np.full((len(ids), 3), np.nan)
    types = np.zeros(len(ids), dtype=np.int64)
    for k, tid in enumerate(ids):
        state = tracks[tid]["state"]
        ok = np.asarray(state["valid"]).reshape(-1).astype(bool)
        if len(ok) != num_steps:
            raise ValueError(f"track {tid!r} has {len(ok)} steps, the scenario has {num_steps}")
        valid[k] = ok
        position[k] = np.where(ok[:, None], np.asarray(state["position"], dtype=np.float64)[:, :2], 0.0)
        velocity[k] = np.where(ok[:, None], np.asarray(state["velocity"], dtype=np.float64)[:, :2], 0.0)
        heading[k] = np.where(ok, np.asarray(state["heading"], dtype=np.float64).reshape(-1), 0.0)
        if ok.any():
            size[k] = [np.median(np.asarray(state[d]).reshape(-1)[ok]) for d in ("length", "width", "height")]
        types[k] = TRACK_TYPES.get(str(tracks[tid].get("type")), AgentType.OTHER)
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
        pickle.UnpicklingError: the file references anything but numpy arrays and builtins.
        ValueError: the file is not a ScenarioNet scenario dict.
    """
    path = Path(path)
    with open(path, "rb") as f:
        data = restricted_load(f)
    if not isinstance(data, dict) or not {"map_features", "tracks", "metadata"} <= set(data):
        raise ValueError(
            f"{path} is not a ScenarioNet scenario: expected a dict with "
            "'map_features', 'tracks' and 'metadata'"
        )
    meta = data["metadata"]
    frame = f"{meta.get('dataset', 'scenarionet')}:global:{meta.get('map', 'unknown')}"
    length = int(data.get("length", len(meta["ts"])))
    timestamps = np.asarray(
        meta.get("ts", np.arange(length) * meta.get("sample_rate", 0.1)), dtype=np.float64
    )
    scene_map = _map_from_features(data["map_features"], frame, path.name)
    tracks = _tracks_from_dict(data["tracks"], str(meta.get("sdc_id")), timestamps, frame)
    return Scene(map=scene_map, tracks=tracks, name=name or scene_name(path))
