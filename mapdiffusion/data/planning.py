"""Ego-centred planning samples from real tracks: the ego, the agents around it, two map crops.

A sample is one moving vehicle taken as the ego at one time step ("now"), in its frame (origin at
its position now, x along its heading now):

* the ego's past ``history_steps`` positions at the log's rate (10 Hz: the raster's faded boxes
  and the comfort metric's past) and its future at ``future_stride`` steps (NAVSIM's 8 poses of
  0.5 s), all observed;
* up to ``max_agents`` other agents nearest to it now (within ``agent_radius``): their history
  at the log's rate and their boxes now and at the future steps, each step with its mask;
* the model's map crop (the raster's extent), and a longer crop of the lane centrelines that the
  planning metrics score the plan against (a plan may leave the model's crop; the road does not
  end there).

Shapes (S samples, A agent slots, H history rows, F future steps, N / L element slots, P points):
    ego_history ``(S, H, 2)`` m (last row now = origin), ego_history_heading ``(S, H)`` rad,
    ego_future ``(S, F, 2)``, ego_size ``(S, 2)``;
    agents_history ``(S, A, H, 2)``, agents_history_heading / _mask ``(S, A, H)``;
    agents_future ``(S, A, F + 1, 2)`` (now first), agents_future_heading / _mask ``(S, A, F + 1)``;
    agent_size ``(S, A, 2)``, agent_type ``(S, A)``; gt ``(S, N, P, 2)``, gt_mask / classes ``(S, N)``;
    lanes ``(S, L, P, 2)``, lane_mask ``(S, L)``;
    light_stop ``(S, G, 2)`` m, light_heading ``(S, G)`` rad, light_red ``(S, G, F)``, light_mask
    ``(S, G)``: the ``G`` nearest signal-controlled lanes' stop points, the lane's direction there,
    and whether the light is red (``STOP`` or ``ARROW_STOP``) at each plan step (all masked where the
    data has no light states).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mapdiffusion.data.patches import PatchConfig, stack_patches
from mapdiffusion.data.sampling import PoseSampler, patches_at
from mapdiffusion.data.schema import VEHICLE_TYPES, AgentType, ElementClass, Scene, SignalState
from mapdiffusion.geometry import to_local, wrap_angle


def _raster_patch() -> PatchConfig:
    return PatchConfig(x_range=(-10.0, 40.0), y_range=(-25.0, 25.0), num_points=11)


def _lane_patch() -> PatchConfig:
    return PatchConfig(
        x_range=(-20.0, 100.0), y_range=(-40.0, 40.0), num_points=20, classes=(ElementClass.CENTERLINE,)
    )


@dataclass(frozen=True)
class PlanningConfig:
    """How planning samples are taken.

    Args:
        history_steps: ``H - 1`` past log steps before now (20 = 2 s at 10 Hz).
        future_steps: ``F`` plan steps (8 = 4 s at 0.5 s).
        future_stride: log steps per plan step (5 = 0.5 s at 10 Hz).
        max_agents: ``A``, the nearest other agents kept.
        agent_radius: agents farther than this now are left out (m).
        patch: the model's map crop (the raster's extent).
        lane_patch: the centreline crop the metrics read.
        sampler: which ego poses are taken (moving vehicles).
        max_per_scene: a seeded subset of each scene's poses (None: all).
        max_lights: ``G``, the nearest signal-controlled stop points kept (within
            ``agent_radius`` + the plan's reach of 100 m).
    """

    history_steps: int = 20
    future_steps: int = 8
    future_stride: int = 5
    max_agents: int = 16
    agent_radius: float = 50.0
    patch: PatchConfig = field(default_factory=_raster_patch)
    lane_patch: PatchConfig = field(default_factory=_lane_patch)
    sampler: PoseSampler = field(
        default_factory=lambda: PoseSampler(stride=10, min_speed=2.0, agent_types=VEHICLE_TYPES)
    )
    max_per_scene: int | None = None
    max_lights: int = 8

    def __post_init__(self) -> None:
        for name in ("history_steps", "future_steps", "future_stride", "max_agents", "max_lights"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.agent_radius <= 0:
            raise ValueError(f"agent_radius must be > 0 m, got {self.agent_radius}")


@dataclass(frozen=True)
class PlanningSamples:
    """Stacked planning samples (see the module docstring for the shapes); index-aligned."""

    ego_history: np.ndarray
    ego_history_heading: np.ndarray
    ego_future: np.ndarray
    ego_size: np.ndarray
    agents_history: np.ndarray
    agents_history_heading: np.ndarray
    agents_history_mask: np.ndarray
    agents_future: np.ndarray
    agents_future_heading: np.ndarray
    agents_future_mask: np.ndarray
    agent_size: np.ndarray
    agent_type: np.ndarray
    gt: np.ndarray
    gt_mask: np.ndarray
    classes: np.ndarray
    lanes: np.ndarray
    lane_mask: np.ndarray
    light_stop: np.ndarray
    light_heading: np.ndarray
    light_red: np.ndarray
    light_mask: np.ndarray
    scenes: np.ndarray

    def __len__(self) -> int:
        return int(self.ego_future.shape[0])


DEFAULT_SIZE = {
    AgentType.PEDESTRIAN: (0.8, 0.8),
    AgentType.CYCLIST: (2.0, 0.8),
    AgentType.MOTORCYCLIST: (2.2, 0.9),
    AgentType.BUS: (12.0, 2.6),
}
"""(length, width) (m) of an agent whose size is unknown, by type; a car's 4.5 x 2.0 otherwise."""


def _size(size: np.ndarray, types: np.ndarray) -> np.ndarray:
    """(length, width), with the type's default where unknown."""
    out = np.asarray(size[..., :2], np.float64).copy()
    fill = np.array([DEFAULT_SIZE.get(AgentType(int(t)), (4.5, 2.0)) for t in types]).reshape(-1, 2)
    return np.where(np.isfinite(out) & (out > 0), out, fill)


RED = (int(SignalState.STOP), int(SignalState.ARROW_STOP))
"""Signal states a plan must not cross the stop line in."""


def _light_geometry(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Stop points ``(L, 2)``, the controlled lane's direction there ``(L,)`` and red ``(L, T)``.

    The direction is that of the lane element with the light's id (its segment nearest the stop
    point); a light whose lane is not in the map is left out. None without light states.
    """
    lights = scene.traffic_lights
    if lights is None or not len(lights.lane_ids) or scene.map.element_ids is None:
        return None
    index = {str(e): i for i, e in enumerate(scene.map.element_ids)}
    stops, directions, reds = [], [], []
    for k, lane_id in enumerate(lights.lane_ids):
        i = index.get(str(lane_id))
        if i is None or len(scene.map.elements[i]) < 2:
            continue
        pts = np.asarray(scene.map.elements[i], np.float64)[:, :2]
        seg = np.diff(pts, axis=0)
        mid = pts[:-1] + seg / 2
        j = int(np.argmin(np.linalg.norm(mid - lights.stop_point[k], axis=-1)))
        stops.append(lights.stop_point[k])
        directions.append(np.arctan2(seg[j, 1], seg[j, 0]))
        reds.append(np.isin(lights.state[k], RED))
    if not stops:
        return None
    return np.asarray(stops), np.asarray(directions), np.asarray(reds)


def scene_planning_samples(scene: Scene, config: PlanningConfig, seed: int = 0) -> PlanningSamples | None:
    """The planning samples of one scene (None when it has none).

    An ego pose qualifies when its whole history and every future step are observed.
    """
    tracks = scene.tracks
    hist, fut, stride = config.history_steps, config.future_steps, config.future_stride
    poses = []
    for p in config.sampler.poses(tracks):
        a, t = p.track_index, p.time_index
        last = t + fut * stride
        if t - hist < 0 or last >= tracks.num_steps:
            continue
        if tracks.valid[a, t - hist : t + 1].all() and tracks.valid[a, t + stride : last + 1 : stride].all():
            poses.append(p)
    if config.max_per_scene is not None and len(poses) > config.max_per_scene:
        keep = np.sort(np.random.default_rng(seed).choice(len(poses), config.max_per_scene, replace=False))
        poses = [poses[k] for k in keep]
    if not poses:
        return None
    lights = _light_geometry(scene)
    patches = patches_at(scene, poses, config.patch)
    lanes = patches_at(scene, poses, config.lane_patch)
    rows = []
    sizes = _size(tracks.size, tracks.type)
    for pose in poses:
        a, t = pose.track_index, pose.time_index
        hist_t = np.arange(t - hist, t + 1)
        fut_t = t + stride * np.arange(0, fut + 1)

        def local(xy: np.ndarray, origin=pose.origin, heading=pose.heading) -> np.ndarray:
            return to_local(xy, origin, heading)

        others = np.flatnonzero(tracks.valid[:, t] & (np.arange(tracks.num_agents) != a))
        dist = np.linalg.norm(tracks.position[others, t] - pose.origin, axis=-1)
        near = others[dist <= config.agent_radius][np.argsort(dist[dist <= config.agent_radius])][
            : config.max_agents
        ]
        k = config.max_agents
        ah = np.zeros((k, hist + 1, 2))
        ahh = np.zeros((k, hist + 1))
        ahm = np.zeros((k, hist + 1), bool)
        af = np.zeros((k, fut + 1, 2))
        afh = np.zeros((k, fut + 1))
        afm = np.zeros((k, fut + 1), bool)
        asz = np.zeros((k, 2))
        aty = np.zeros(k, np.int64)
        for i, j in enumerate(near):
            ahm[i] = tracks.valid[j, hist_t]
            ah[i] = np.where(ahm[i, :, None], local(tracks.position[j, hist_t]), 0.0)
            ahh[i] = np.where(ahm[i], wrap_angle(tracks.heading[j, hist_t] - pose.heading), 0.0)
            afm[i] = tracks.valid[j, fut_t]
            af[i] = np.where(afm[i, :, None], local(tracks.position[j, fut_t]), 0.0)
            afh[i] = np.where(afm[i], wrap_angle(tracks.heading[j, fut_t] - pose.heading), 0.0)
            asz[i] = sizes[j]
            aty[i] = int(tracks.type[j])
        g = config.max_lights
        ls, lh, lr, lm = np.zeros((g, 2)), np.zeros(g), np.zeros((g, fut), bool), np.zeros(g, bool)
        if lights is not None:
            stop, direction, red = lights
            d = np.linalg.norm(stop - pose.origin, axis=-1)
            chosen = np.argsort(d)[: min(g, int((d <= config.agent_radius + 100.0).sum()))]
            n_l = len(chosen)
            ls[:n_l] = local(stop[chosen])
            lh[:n_l] = wrap_angle(direction[chosen] - pose.heading)
            lr[:n_l] = red[chosen][:, fut_t[1:]]
            lm[:n_l] = True
        rows.append(
            (
                local(tracks.position[a, hist_t]),
                wrap_angle(tracks.heading[a, hist_t] - pose.heading),
                local(tracks.position[a, fut_t[1:]]),
                sizes[a],
                ah,
                ahh,
                ahm,
                af,
                afh,
                afm,
                asz,
                aty,
                ls,
                lh,
                lr,
                lm,
            )
        )
    cols = [np.stack(c) for c in zip(*rows)]
    batch, lane_batch = stack_patches(patches), stack_patches(lanes)
    f32 = lambda x: x.astype(np.float32)  # noqa: E731
    return PlanningSamples(
        ego_history=f32(cols[0]),
        ego_history_heading=f32(cols[1]),
        ego_future=f32(cols[2]),
        ego_size=f32(cols[3]),
        agents_history=f32(cols[4]),
        agents_history_heading=f32(cols[5]),
        agents_history_mask=cols[6],
        agents_future=f32(cols[7]),
        agents_future_heading=f32(cols[8]),
        agents_future_mask=cols[9],
        agent_size=f32(cols[10]),
        agent_type=cols[11],
        gt=f32(batch.points),
        gt_mask=batch.mask,
        classes=np.where(batch.mask, batch.classes, 0),
        lanes=f32(lane_batch.points),
        lane_mask=lane_batch.mask,
        light_stop=f32(cols[12]),
        light_heading=f32(cols[13]),
        light_red=cols[14],
        light_mask=cols[15],
        scenes=np.full(len(poses), scene.name),
    )


def concatenate_planning(parts: Sequence[PlanningSamples]) -> PlanningSamples:
    """One set from several (element slots padded to the largest N and L).

    Raises:
        ValueError: ``parts`` is empty.
    """
    if not parts:
        raise ValueError("parts must hold at least one PlanningSamples")
    out = {}
    for name in PlanningSamples.__dataclass_fields__:
        arrays = [getattr(p, name) for p in parts]
        if name in ("gt", "gt_mask", "classes", "lanes", "lane_mask"):
            width = max(a.shape[1] for a in arrays)
            arrays = [np.pad(a, [(0, 0), (0, width - a.shape[1])] + [(0, 0)] * (a.ndim - 2)) for a in arrays]
        out[name] = np.concatenate(arrays)
    return PlanningSamples(**out)
