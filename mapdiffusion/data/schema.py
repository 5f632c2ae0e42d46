"""The one schema every reader produces: map polylines, agent tracks, and a scene that pairs them.

Readers for Argoverse 2, nuScenes (ScenarioNet), CommonRoad and the Waymo Open Motion JSON all
return these types, so the patch extraction and everything downstream never sees a
dataset-specific layout. Coordinates are metres in the frame named by ``frame`` (for example
``"av2:city:PIT"``); a map and the tracks of one scene always share that frame. A scene may also
carry per-step traffic-light states (:class:`TrafficLights`) and reader facts
(``Scene.attributes``).
"""

from __future__ import annotations

import enum
import operator
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np


class ElementClass(enum.IntEnum):
    """Classes of vectorised map elements (polylines)."""

    DIVIDER = 0
    """A painted lane divider between two lanes (dashed or solid)."""
    BOUNDARY = 1
    """The edge of the drivable surface (road edge, kerb)."""
    PED_CROSSING = 2
    """A pedestrian crossing, stored as a closed polygon (first point repeated at the end)."""
    CENTERLINE = 3
    """The centre line of a lane, along the direction of travel."""


class AgentType(enum.IntEnum):
    """Kinds of tracked agents, coarse enough to be shared by every dataset."""

    VEHICLE = 0
    BUS = 1
    """Buses and other large passenger vehicles."""
    PEDESTRIAN = 2
    CYCLIST = 3
    MOTORCYCLIST = 4
    STATIC = 5
    """Objects that do not move by themselves: cones, bollards, barriers, signs."""
    OTHER = 6
    """Anything else (animals, strollers, unknown)."""


class SignalState(enum.IntEnum):
    """States of a traffic signal controlling one lane (the Waymo Open Motion vocabulary)."""

    UNKNOWN = 0
    """Not observed at this step, or observed in an unknown state."""
    STOP = 1
    """A solid red light."""
    CAUTION = 2
    """A solid yellow light."""
    GO = 3
    """A solid green light."""
    ARROW_STOP = 4
    """A red arrow."""
    ARROW_CAUTION = 5
    """A yellow arrow."""
    ARROW_GO = 6
    """A green arrow."""


VEHICLE_TYPES: tuple[AgentType, ...] = (AgentType.VEHICLE, AgentType.BUS, AgentType.MOTORCYCLIST)
"""Agent types that drive in lanes, used to pick moving poses for patches."""


def _as_points(value: object, name: str, min_points: int) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 2 or len(array) < min_points:
        raise ValueError(f"{name} must have shape (K, 2) with K >= {min_points}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return array


@dataclass(frozen=True)
class MapData:
    """A vectorised map: polylines with a class each, in one metric frame.

    Args:
        elements: polylines, each ``(K_i, 2)`` with ``K_i >= 2`` (m). Stored as float64.
        classes: one :class:`ElementClass` per element (ints are converted).
        frame: name of the coordinate frame, e.g. ``"av2:city:PIT"`` or
            ``"nuscenes:global:boston-seaport"``.
        source: an identifier of where the map came from (a file name or log id).
        drivable_areas: optional polygons of the drivable surface, each ``(K, 2)`` with
            ``K >= 3`` (m), not closed (the last vertex connects to the first).
        element_ids: optional source ids of the elements, one string per element.

    Raises:
        ValueError: an element or polygon has the wrong shape or non-finite values, or the
            lengths of ``elements``, ``classes`` and ``element_ids`` differ.
    """

    elements: Sequence[np.ndarray]
    classes: Sequence[ElementClass]
    frame: str
    source: str
    drivable_areas: Sequence[np.ndarray] = field(default_factory=tuple)
    element_ids: Sequence[str] | None = None

    def __post_init__(self) -> None:
        elements = tuple(_as_points(e, f"elements[{i}]", 2) for i, e in enumerate(self.elements))
        if len(self.classes) != len(elements):
            raise ValueError(
                f"classes must have one entry per element: got {len(self.classes)} classes "
                f"for {len(elements)} elements"
            )
        classes = tuple(ElementClass(int(c)) for c in self.classes)
        areas = tuple(_as_points(a, f"drivable_areas[{i}]", 3) for i, a in enumerate(self.drivable_areas))
        if self.element_ids is not None:
            if len(self.element_ids) != len(elements):
                raise ValueError(
                    f"element_ids must have one entry per element: got {len(self.element_ids)} "
                    f"for {len(elements)} elements"
                )
            object.__setattr__(self, "element_ids", tuple(str(i) for i in self.element_ids))
        if not isinstance(self.frame, str) or not self.frame:
            raise ValueError(f"frame must be a non-empty string, got {self.frame!r}")
        object.__setattr__(self, "elements", elements)
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "drivable_areas", areas)

    def __len__(self) -> int:
        return len(self.elements)

    def of_class(self, cls: ElementClass) -> list[np.ndarray]:
        """The polylines of one class, ``(K_i, 2)`` each (m)."""
        return [e for e, c in zip(self.elements, self.classes, strict=True) if c == cls]

    def class_counts(self) -> dict[ElementClass, int]:
        """Number of elements per class (classes with none are included with 0)."""
        return {cls: sum(c == cls for c in self.classes) for cls in ElementClass}


@dataclass(frozen=True)
class Tracks:
    """Agent trajectories on a shared time axis.

    Entries where ``valid`` is False carry no information (readers store zeros there).

    Args:
        timestamps: ``(T,)`` strictly increasing times (s), relative to the first step of the log.
        position: ``(A, T, 2)`` positions of the box centres (m).
        heading: ``(A, T)`` yaw, counter-clockwise from +x (rad).
        velocity: ``(A, T, 2)`` velocities (m/s).
        valid: ``(A, T)`` True where the agent was observed.
        type: ``(A,)`` :class:`AgentType` values.
        size: ``(A, 2)`` length and width, or ``(A, 3)`` with height (m); NaN where unknown.
        track_ids: ``A`` unique track identifiers.
        frame: name of the coordinate frame, the same as the map's.
        ego: index of the ego (recording) vehicle, or None when the data has none.
        to_predict: indices along A of the tracks the dataset asks to predict (WOMD's
            ``tracks_to_predict``); empty when the data names none. Stored as a tuple of ints.

    Raises:
        ValueError: an array has the wrong shape or dtype, ids repeat, or ``ego`` or an entry of
            ``to_predict`` is out of range (or ``to_predict`` repeats an index).
        TypeError: an entry of ``to_predict`` is not an integer.
    """

    timestamps: np.ndarray
    position: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    type: np.ndarray
    size: np.ndarray
    track_ids: Sequence[str]
    frame: str
    ego: int | None = None
    to_predict: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        timestamps = np.asarray(self.timestamps, dtype=np.float64)
        if timestamps.ndim != 1:
            raise ValueError(f"timestamps must have shape (T,), got {timestamps.shape}")
        if len(timestamps) > 1 and not (np.diff(timestamps) > 0).all():
            raise ValueError("timestamps must be strictly increasing")
        num_steps = len(timestamps)
        position = np.asarray(self.position, dtype=np.float64)
        if position.ndim != 3 or position.shape[1:] != (num_steps, 2):
            raise ValueError(f"position must have shape (A, {num_steps}, 2), got {position.shape}")
        num_agents = position.shape[0]
        expected = {
            "heading": (num_agents, num_steps),
            "velocity": (num_agents, num_steps, 2),
            "valid": (num_agents, num_steps),
            "type": (num_agents,),
        }
        arrays = {
            "heading": np.asarray(self.heading, dtype=np.float64),
            "velocity": np.asarray(self.velocity, dtype=np.float64),
            "valid": np.asarray(self.valid),
            "type": np.asarray(self.type),
        }
        for name, shape in expected.items():
            if arrays[name].shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {arrays[name].shape}")
        if arrays["valid"].dtype != np.bool_:
            raise ValueError(f"valid must be a bool array, got dtype {arrays['valid'].dtype}")
        known = {int(t) for t in AgentType}
        types = arrays["type"].astype(np.int64)
        if not set(types.tolist()) <= known:
            raise ValueError(f"type must hold AgentType values {sorted(known)}, got {set(types)}")
        size = np.asarray(self.size, dtype=np.float64)
        if size.ndim != 2 or size.shape[0] != num_agents or size.shape[1] not in (2, 3):
            raise ValueError(f"size must have shape ({num_agents}, 2) or ({num_agents}, 3), got {size.shape}")
        ids = tuple(str(i) for i in self.track_ids)
        if len(ids) != num_agents:
            raise ValueError(f"track_ids must have {num_agents} entries, got {len(ids)}")
        if len(set(ids)) != len(ids):
            raise ValueError("track_ids must be unique")
        if self.ego is not None and not 0 <= int(self.ego) < num_agents:
            raise ValueError(f"ego must be None or an index in [0, {num_agents}), got {self.ego}")
        try:
            to_predict = tuple(operator.index(i) for i in self.to_predict)
        except TypeError:
            raise TypeError(f"to_predict must hold integer track indices, got {self.to_predict!r}") from None
        out_of_range = [i for i in to_predict if not 0 <= i < num_agents]
        if out_of_range:
            raise ValueError(f"to_predict must hold indices in [0, {num_agents}), got {out_of_range}")
        if len(set(to_predict)) != len(to_predict):
            raise ValueError(f"to_predict must not repeat an index, got {to_predict}")
        valid = arrays["valid"]
        for name, value in (("position", position), ("heading", arrays["heading"])):
            if not np.isfinite(value[valid]).all():
                raise ValueError(f"{name} has NaN or infinite values where valid is True")
        object.__setattr__(self, "timestamps", timestamps)
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "heading", arrays["heading"])
        object.__setattr__(self, "velocity", arrays["velocity"])
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "type", types)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "track_ids", ids)
        object.__setattr__(self, "ego", None if self.ego is None else int(self.ego))
        object.__setattr__(self, "to_predict", to_predict)

    @property
    def num_agents(self) -> int:
        """A, the number of tracks."""
        return self.position.shape[0]

    @property
    def num_steps(self) -> int:
        """T, the number of time steps."""
        return len(self.timestamps)

    @property
    def speed(self) -> np.ndarray:
        """``(A, T)`` speed (m/s); 0 where invalid."""
        return np.where(self.valid, np.linalg.norm(self.velocity, axis=-1), 0.0)

    def index_of(self, track_id: str) -> int:
        """Index along A of a track id.

        Raises:
            KeyError: no track has this id.
        """
        try:
            return self.track_ids.index(str(track_id))
        except ValueError:
            raise KeyError(f"no track with id {track_id!r}") from None


@dataclass(frozen=True)
class TrafficLights:
    """Per-step states of the traffic signals that control lanes, on the tracks' time axis.

    Args:
        lane_ids: ``L`` unique ids of the controlled lanes (the map's ``element_ids`` where the
            reader keeps the lanes).
        state: ``(L, T)`` :class:`SignalState` values; ``UNKNOWN`` where not observed.
        stop_point: ``(L, 2)`` where each lane's traffic must stop (m), in the scene's frame.

    Raises:
        ValueError: an array has the wrong shape, a state is not a :class:`SignalState`, a stop
            point is not finite, or lane ids repeat.
    """

    lane_ids: Sequence[str]
    state: np.ndarray
    stop_point: np.ndarray

    def __post_init__(self) -> None:
        ids = tuple(str(i) for i in self.lane_ids)
        if len(set(ids)) != len(ids):
            raise ValueError("lane_ids must be unique")
        num_lanes = len(ids)
        state = np.asarray(self.state)
        if state.ndim != 2 or state.shape[0] != num_lanes:
            raise ValueError(f"state must have shape ({num_lanes}, T), got {state.shape}")
        if state.size and not np.issubdtype(state.dtype, np.integer):
            raise ValueError(f"state must be an integer array of SignalState values, got dtype {state.dtype}")
        state = state.astype(np.int64)
        known = {int(s) for s in SignalState}
        if not set(np.unique(state).tolist()) <= known:
            raise ValueError(
                f"state must hold SignalState values {sorted(known)}, got {sorted(set(state.ravel().tolist()) - known)}"
            )
        stop_point = np.asarray(self.stop_point, dtype=np.float64)
        if stop_point.shape != (num_lanes, 2):
            raise ValueError(f"stop_point must have shape ({num_lanes}, 2), got {stop_point.shape}")
        if not np.isfinite(stop_point).all():
            raise ValueError("stop_point contains NaN or infinite coordinates")
        object.__setattr__(self, "lane_ids", ids)
        object.__setattr__(self, "state", state)
        object.__setattr__(self, "stop_point", stop_point)

    def __len__(self) -> int:
        return len(self.lane_ids)

    @property
    def num_steps(self) -> int:
        """T, the number of time steps."""
        return self.state.shape[1]


@dataclass(frozen=True)
class Scene:
    """A map and the tracks recorded on it, under one name.

    Args:
        map: the vectorised map.
        tracks: the agents' trajectories, in the map's frame.
        name: a stable name such as ``"av2-sensor:7fab2350"``.
        traffic_lights: per-step signal states on the tracks' time axis, or None when the data
            has none.
        attributes: facts the reader found about the file, such as ``{"heading_unit": "deg"}``;
            stored as a plain ``dict`` copy.

    Raises:
        ValueError: the map and the tracks are in different frames, or the traffic lights have
            another number of steps than the tracks.
        TypeError: ``traffic_lights`` is not a :class:`TrafficLights`, or ``attributes`` is not a
            mapping of strings to strings.
    """

    map: MapData
    tracks: Tracks
    name: str
    traffic_lights: TrafficLights | None = None
    attributes: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.map.frame != self.tracks.frame:
            raise ValueError(
                f"map and tracks must share a frame: map.frame={self.map.frame!r}, "
                f"tracks.frame={self.tracks.frame!r}"
            )
        if self.traffic_lights is not None:
            if not isinstance(self.traffic_lights, TrafficLights):
                raise TypeError(
                    f"traffic_lights must be a TrafficLights or None, got {type(self.traffic_lights).__name__}"
                )
            if self.traffic_lights.num_steps != self.tracks.num_steps:
                raise ValueError(
                    f"traffic_lights must have the tracks' {self.tracks.num_steps} steps, "
                    f"got {self.traffic_lights.num_steps}"
                )
        if not isinstance(self.attributes, Mapping):
            raise TypeError(
                f"attributes must be a mapping of str to str, got {type(self.attributes).__name__}"
            )
        attributes = dict(self.attributes)
        wrong = {k: v for k, v in attributes.items() if not (isinstance(k, str) and isinstance(v, str))}
        if wrong:
            raise TypeError(f"attributes must map str to str, got {wrong!r}")
        object.__setattr__(self, "attributes", attributes)
