"""CommonRoad scenario XML (2018b, 2020a) read with ``xml.etree``: lanelets and dynamic obstacles.

Lanelets become map elements:

* a bound that a neighbouring lanelet shares (``adjacentLeft``/``adjacentRight``, either driving
  direction) is a DIVIDER, kept once (the two copies are sampled differently, so the adjacency
  decides, not the coordinates); a bound with no neighbour on its side is a BOUNDARY; bounds
  of successive lanelets that meet end to end are joined into one polyline;
* each lanelet's CENTERLINE is the mean of its bounds (resampled to a common count first when
  their vertex counts differ, as CommonRoad requires them to be equal);
* each lanelet's outline (left bound, then the right bound reversed) is a drivable-area polygon.

Dynamic obstacles (``<dynamicObstacle>`` in 2020a, ``<obstacle>`` with role ``dynamic`` in 2018b)
become tracks on the scenario's time grid (``timeStepSize`` s). Their ``velocity`` is a speed
along the orientation, so the velocity vector is ``v (cos θ, sin θ)``. The planning problem's
initial state is not a recorded track, so the tracks have no ego.

Bad input raises :class:`~mapdiffusion.data.errors.DataFormatError` naming the file and the
element, as a path such as ``lanelet[id=3]/leftBound/point[2]/x``; numbers must be finite.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from mapdiffusion.data.errors import FILE_FIELD, DataFormatError
from mapdiffusion.data.schema import AgentType, ElementClass, MapData, Scene, Tracks
from mapdiffusion.geometry import concatenate_chain, join_polylines, resample_polyline

logger = logging.getLogger(__name__)

OBSTACLE_TYPES: dict[str, AgentType] = {
    "car": AgentType.VEHICLE,
    "truck": AgentType.VEHICLE,
    "priorityVehicle": AgentType.VEHICLE,
    "taxi": AgentType.VEHICLE,
    "parkedVehicle": AgentType.VEHICLE,
    "bus": AgentType.BUS,
    "bicycle": AgentType.CYCLIST,
    "motorcycle": AgentType.MOTORCYCLIST,
    "pedestrian": AgentType.PEDESTRIAN,
    "constructionZone": AgentType.STATIC,
    "roadBoundary": AgentType.STATIC,
    "building": AgentType.STATIC,
    "pillar": AgentType.STATIC,
    "median_strip": AgentType.STATIC,
}
"""CommonRoad obstacle types; anything else is OTHER."""


def _number(text: str | None, field: str, path: Path) -> float:
    """A finite number from an element's or attribute's text."""
    if text is None:
        raise DataFormatError(path, field, "missing")
    try:
        value = float(text)
    except ValueError:
        raise DataFormatError(path, field, f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise DataFormatError(path, field, f"expected a finite number, got {text!r}")
    return value


def _points(bound: ET.Element, field: str, path: Path) -> np.ndarray:
    points = bound.findall("point")
    if len(points) < 2:
        raise DataFormatError(path, field, f"has {len(points)} points, needs at least 2")
    return np.array(
        [
            [_number(p.findtext(a), f"{field}/point[{k}]/{a}", path) for a in "xy"]
            for k, p in enumerate(points)
        ],
        dtype=np.float64,
    )


def _exact(state: ET.Element, tag: str, field: str, path: Path) -> float | None:
    node = state.find(tag)
    if node is None:
        return None
    text = node.findtext("exact")
    return None if text is None else _number(text, f"{field}/{tag}/exact", path)


def _bound_key(line: np.ndarray) -> frozenset[bytes]:
    rounded = np.round(line * 100).astype(np.int64)
    return frozenset({rounded.tobytes(), rounded[::-1].tobytes()})


def _read_map(root: ET.Element, frame: str, path: Path) -> MapData:
    lanelets = {}
    for ll in root.findall("lanelet"):
        left, right = ll.find("leftBound"), ll.find("rightBound")
        field = f"lanelet[id={ll.get('id')}]"
        if left is None or right is None:
            raise DataFormatError(path, field, f"lanelet {ll.get('id')} lacks a leftBound or rightBound")
        entry = {
            "left": _points(left, f"{field}/leftBound", path),
            "right": _points(right, f"{field}/rightBound", path),
        }
        for side in ("left", "right"):
            adj = ll.find(f"adjacent{side.capitalize()}")
            # the neighbour's bound that coincides with ours: its other side if it drives the
            # same way, the same side if it drives the opposite way
            same = adj is None or adj.get("drivingDir", "same") == "same"
            other = {"left": "right", "right": "left"}[side] if same else side
            entry[f"adj_{side}"] = None if adj is None else (adj.get("ref"), other)
        lanelets[ll.get("id")] = entry
    bounds: dict[ElementClass, list[tuple[str, np.ndarray]]] = {
        ElementClass.DIVIDER: [],
        ElementClass.BOUNDARY: [],
    }
    taken: set[tuple[str, str]] = set()
    seen: set[frozenset[bytes]] = set()
    for lid, ll in lanelets.items():
        for side in ("left", "right"):
            key = _bound_key(ll[side])
            if (lid, side) in taken or key in seen:
                continue
            seen.add(key)
            neighbour = ll[f"adj_{side}"]
            if neighbour is not None:
                taken.add(neighbour)
            cls = ElementClass.BOUNDARY if neighbour is None else ElementClass.DIVIDER
            bounds[cls].append((f"lanelet:{lid}:{side}", ll[side]))
    elements, classes, ids, areas = [], [], [], []
    for cls, named in bounds.items():
        lines = [line for _, line in named]
        for chain in join_polylines(lines):
            elements.append(concatenate_chain(lines, chain))
            classes.append(cls)
            ids.append("+".join(named[c if c >= 0 else ~c][0] for c in chain))
    for lid, ll in lanelets.items():
        left, right = ll["left"], ll["right"]
        if len(left) != len(right):
            n = max(len(left), len(right))
            left, right = resample_polyline(left, n), resample_polyline(right, n)
        elements.append(0.5 * (left + right))
        classes.append(ElementClass.CENTERLINE)
        ids.append(f"lanelet:{lid}:centerline")
        areas.append(np.concatenate([ll["left"], ll["right"][::-1]]))
    return MapData(
        elements=elements,
        classes=classes,
        frame=frame,
        source=path.name,
        drivable_areas=areas,
        element_ids=ids,
    )


def _dynamic_obstacles(root: ET.Element) -> list[ET.Element]:
    obstacles = root.findall("dynamicObstacle")
    obstacles += [o for o in root.findall("obstacle") if (o.findtext("role") or "").strip() == "dynamic"]
    return obstacles


def _read_tracks(root: ET.Element, frame: str, path: Path) -> Tracks:
    dt = _number(root.get("timeStepSize", "0.1"), "commonRoad@timeStepSize", path)
    if dt <= 0:
        raise DataFormatError(path, "commonRoad@timeStepSize", f"must be positive (s), got {dt}")
    rows = []  # (agent, step, x, y, heading, speed)
    types, sizes, ids = [], [], []
    for obstacle in _dynamic_obstacles(root):
        k = len(ids)
        ids.append(obstacle.get("id"))
        field = f"{obstacle.tag}[id={ids[-1]}]"
        types.append(OBSTACLE_TYPES.get((obstacle.findtext("type") or "").strip(), AgentType.OTHER))
        rect = obstacle.find("shape/rectangle")
        sizes.append(
            [_number(rect.findtext(d), f"{field}/shape/rectangle/{d}", path) for d in ("length", "width")]
            if rect is not None
            else [np.nan, np.nan]
        )
        states = [("initialState", obstacle.find("initialState"))]
        states += [(f"trajectory/state[{j}]", s) for j, s in enumerate(obstacle.findall("trajectory/state"))]
        for name, state in states:
            if state is None:
                continue
            where = f"{field}/{name}"
            point = state.find("position/point")
            step = _exact(state, "time", where, path)
            if point is None or step is None:
                logger.debug("%s: obstacle %s has a state without exact position/time", path.name, ids[-1])
                continue
            rows.append(
                (
                    k,
                    int(round(step)),
                    *(_number(point.findtext(a), f"{where}/position/point/{a}", path) for a in "xy"),
                    _exact(state, "orientation", where, path) or 0.0,
                    _exact(state, "velocity", where, path) or 0.0,
                )
            )
    table = np.array(rows, dtype=np.float64).reshape(-1, 6)
    num_steps = int(table[:, 1].max()) + 1 if len(table) else 0
    first = int(table[:, 1].min()) if len(table) else 0
    steps = table[:, 1].astype(int) - first
    agents = table[:, 0].astype(int)
    num_steps -= first
    shape = (len(ids), num_steps)
    position, velocity = np.zeros((*shape, 2)), np.zeros((*shape, 2))
    heading, valid = np.zeros(shape), np.zeros(shape, dtype=bool)
    position[agents, steps] = table[:, 2:4]
    heading[agents, steps] = table[:, 4]
    velocity[agents, steps] = table[:, 5:6] * np.stack([np.cos(table[:, 4]), np.sin(table[:, 4])], -1)
    valid[agents, steps] = True
    return _tracks(
        path,
        timestamps=(np.arange(num_steps) + first) * dt,
        position=position,
        heading=heading,
        velocity=velocity,
        valid=valid,
        type=np.array(types, dtype=np.int64),
        size=np.array(sizes, dtype=np.float64).reshape(-1, 2),
        track_ids=ids,
        frame=frame,
    )


def _tracks(path: Path, **fields) -> Tracks:
    try:
        return Tracks(**fields)
    except ValueError as e:  # what the element checks leave to the schema, e.g. repeated ids
        raise DataFormatError(path, "dynamicObstacle", str(e)) from e


def read_commonroad(path: str | Path, name: str | None = None) -> Scene:
    """Read a CommonRoad XML scenario into a scene in its own local frame.

    Args:
        path: the XML file.
        name: scene name; ``"commonroad:<file stem>"`` when None.

    Returns:
        A scene in the frame ``"commonroad:<benchmark id>"``.

    Raises:
        FileNotFoundError: the file does not exist.
        DataFormatError: (a ``ValueError``) the file is not well-formed XML or not a CommonRoad
            scenario, a lanelet lacks a bound or has fewer than 2 points on one, or a number is
            missing, malformed or not finite.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, LookupError) as e:  # LookupError: an unknown encoding in the declaration
        raise DataFormatError(path, FILE_FIELD, f"not well-formed XML ({e})") from e
    if root.tag != "commonRoad":
        raise DataFormatError(path, "<root>", f"not a CommonRoad scenario: root element is <{root.tag}>")
    frame = f"commonroad:{root.get('benchmarkID', path.stem)}"
    try:
        scene_map = _read_map(root, frame, path)
    except DataFormatError:
        raise
    except ValueError as e:  # finite inputs can still overflow to inf (coordinates near 1e308)
        raise DataFormatError(path, "lanelet", str(e)) from e
    return Scene(
        map=scene_map, tracks=_read_tracks(root, frame, path), name=name or f"commonroad:{path.stem}"
    )
