"""Poses for patches, taken along real moving tracks, and the patches cut at them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mapdiffusion.data.patches import MapPatch, PatchConfig, extract_patches
from mapdiffusion.data.schema import VEHICLE_TYPES, AgentType, Scene, Tracks


@dataclass(frozen=True)
class Pose:
    """A pose on a track: where and which way an agent faced at one time step.

    Args:
        track_index: index along A of the track.
        time_index: index along T.
        origin: ``(2,)`` position (m).
        heading: yaw (rad).
    """

    track_index: int
    time_index: int
    origin: np.ndarray
    heading: float


@dataclass(frozen=True)
class PoseSampler:
    """Picks poses along moving tracks: the ego and agents of ``agent_types``.

    On each selected track, the steps where it is valid and faster than ``min_speed`` are taken
    every ``stride`` steps from a random offset in ``[0, stride)``; ``max_poses`` then keeps a
    random subset. The same ``seed`` gives the same poses.

    Args:
        stride: take every ``stride``-th eligible step of a track (>= 1).
        min_speed: only steps with speed above this (m/s).
        agent_types: which agent types' tracks are used, besides the ego.
        include_ego: use the ego track (when the tracks have one).
        max_poses: keep at most this many poses in all (None keeps all).
        seed: seed of the random offsets and subset.

    Raises:
        ValueError: ``stride < 1``, a negative ``min_speed`` or ``max_poses < 1``.
    """

    stride: int = 10
    min_speed: float = 1.0
    agent_types: tuple[AgentType, ...] = field(default_factory=lambda: VEHICLE_TYPES)
    include_ego: bool = True
    max_poses: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if int(self.stride) < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")
        if self.min_speed < 0:
            raise ValueError(f"min_speed must be >= 0 m/s, got {self.min_speed}")
        if self.max_poses is not None and int(self.max_poses) < 1:
            raise ValueError(f"max_poses must be None or >= 1, got {self.max_poses}")
        object.__setattr__(self, "agent_types", tuple(AgentType(int(t)) for t in self.agent_types))

    def to_dict(self) -> dict:
        """A JSON-serialisable form (agent types as names)."""
        return {
            "stride": int(self.stride),
            "min_speed": float(self.min_speed),
            "agent_types": [t.name for t in self.agent_types],
            "include_ego": bool(self.include_ego),
            "max_poses": self.max_poses,
            "seed": int(self.seed),
        }

    def poses(self, tracks: Tracks) -> list[Pose]:
        """The poses on ``tracks``, ordered by track then time."""
        rng = np.random.default_rng(self.seed)
        wanted = np.isin(tracks.type, [int(t) for t in self.agent_types])
        if tracks.ego is not None:
            wanted[tracks.ego] = self.include_ego
        moving = tracks.valid & (tracks.speed > self.min_speed)
        chosen: list[tuple[int, int]] = []
        for a in range(tracks.num_agents):
            offset = int(rng.integers(self.stride))
            if not wanted[a]:
                continue
            steps = np.flatnonzero(moving[a])
            chosen += [(a, int(t)) for t in steps[offset :: self.stride]]
        if self.max_poses is not None and len(chosen) > self.max_poses:
            keep = np.sort(rng.choice(len(chosen), size=int(self.max_poses), replace=False))
            chosen = [chosen[k] for k in keep]
        return [Pose(a, t, tracks.position[a, t].copy(), float(tracks.heading[a, t])) for a, t in chosen]


def patches_at(scene: Scene, poses: Sequence[Pose], config: PatchConfig | None = None) -> list[MapPatch]:
    """Cut a patch of ``scene.map`` at each pose."""
    if not poses:
        return []
    return extract_patches(
        scene.map,
        np.stack([p.origin for p in poses]),
        np.array([p.heading for p in poses]),
        config,
        scene=scene.name,
        time_indices=[p.time_index for p in poses],
        track_indices=[p.track_index for p in poses],
    )


def sample_patches(
    scene: Scene, config: PatchConfig | None = None, sampler: PoseSampler | None = None
) -> list[MapPatch]:
    """Patches at the poses ``sampler`` picks on the scene's tracks (defaults when None)."""
    return patches_at(scene, (sampler or PoseSampler()).poses(scene.tracks), config)
