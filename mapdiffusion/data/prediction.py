"""Agent-centred trajectory-prediction samples from real tracks, each with its map patch.

A sample is one moving vehicle at one time step ("now"): its past ``history_steps`` and next
``future_steps`` positions and headings, and the ground-truth map patch cut around it, all in the
agent's frame (origin at its position now, x along its heading now). The default is the paper's
nuScenes protocol, 2 s of history and 3 s of future at 10 Hz.

Shapes (one :class:`PredictionSamples` of S samples, N element slots, P points):
    gt ``(S, N, P, 2)`` m, gt_mask ``(S, N)``, classes ``(S, N)``;
    history ``(S, H + 1, 2)`` m (last row = now = the origin), history_heading ``(S, H + 1)`` rad,
    history_mask ``(S, H + 1)``; future ``(S, F, 2)`` m, future_heading ``(S, F)`` rad,
    future_mask ``(S, F)``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mapdiffusion.data.discover import SceneRef
from mapdiffusion.data.patches import PatchConfig, stack_patches
from mapdiffusion.data.sampling import PoseSampler, patches_at
from mapdiffusion.data.schema import Scene
from mapdiffusion.geometry import to_local, wrap_angle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PredictionConfig:
    """How prediction samples are taken.

    Args:
        history_steps: ``H``, past steps before now (20 = 2 s at 10 Hz).
        future_steps: ``F``, future steps predicted (30 = 3 s at 10 Hz).
        step: track steps per sample step (1 keeps 10 Hz tracks at 10 Hz, 2 gives 5 Hz).
        min_future: a sample needs at least this many valid future steps.
        patch: how the map patch around the agent is cut.
        sampler: which poses (tracks, speeds, stride) are candidates for "now".
        max_per_scene: keep at most this many samples per scene (a seeded subset; None keeps all).

    Raises:
        ValueError: a step count below 1, or ``min_future`` outside ``[1, future_steps]``.
    """

    history_steps: int = 20
    future_steps: int = 30
    step: int = 1
    min_future: int = 10
    patch: PatchConfig = field(default_factory=PatchConfig)
    sampler: PoseSampler = field(default_factory=lambda: PoseSampler(stride=5, min_speed=2.0))
    max_per_scene: int | None = None

    def __post_init__(self) -> None:
        for name in ("history_steps", "future_steps", "step"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 1 <= int(self.min_future) <= int(self.future_steps):
            raise ValueError(
                f"min_future must lie in [1, future_steps={self.future_steps}], got {self.min_future}"
            )
        if self.max_per_scene is not None and int(self.max_per_scene) < 1:
            raise ValueError(f"max_per_scene must be >= 1 or None, got {self.max_per_scene}")


@dataclass(frozen=True)
class PredictionSamples:
    """Stacked prediction samples (see the module docstring for the shapes); index-aligned."""

    gt: np.ndarray
    gt_mask: np.ndarray
    classes: np.ndarray
    history: np.ndarray
    history_heading: np.ndarray
    history_mask: np.ndarray
    future: np.ndarray
    future_heading: np.ndarray
    future_mask: np.ndarray
    scenes: np.ndarray

    def __len__(self) -> int:
        return int(self.gt.shape[0])

    def subset(self, index: np.ndarray | Sequence[int]) -> PredictionSamples:
        """The samples at ``index``, in that order."""
        index = np.asarray(index)
        return PredictionSamples(**{k: getattr(self, k)[index] for k in self.__dataclass_fields__})


TURN_DEG = 30.0
"""A sample turns when its heading changes by at least this much over its ground-truth future (deg)."""


def turning(samples: PredictionSamples, min_turn_deg: float = TURN_DEG) -> np.ndarray:
    """``(S,)`` True for the samples whose ground-truth future turns.

    The turning subset is defined from the future alone: the agent's heading at its last valid
    future step differs from its heading now (0 in the agent's frame) by at least
    ``min_turn_deg``, wrapped to [0°, 180°]. Lane changes and gentle curves stay below 30°; turns
    at intersections, U-turns and sharp curves are above it. Samples without a valid future step
    are not turning.
    """
    mask = samples.future_mask
    if mask.shape[1] == 0:
        return np.zeros(len(samples), bool)
    last = np.where(mask, np.arange(mask.shape[1]), -1).max(1)
    final = np.take_along_axis(samples.future_heading, np.maximum(last, 0)[:, None], 1)[:, 0]
    return (last >= 0) & (np.abs(wrap_angle(final)) >= np.deg2rad(min_turn_deg))


def turn_ahead(
    samples: PredictionSamples, min_turn_deg: float = TURN_DEG, max_history_turn_deg: float = 5.0
) -> np.ndarray:
    """``(S,)`` True for turning samples (:func:`turning`) whose history does not show the turn:
    over the observed history the heading changed by at most ``max_history_turn_deg``. There the
    past alone cannot tell that a turn comes; only the map can.
    """
    first = np.where(samples.history_mask, np.arange(samples.history_mask.shape[1]), np.inf).min(1)
    first = np.nan_to_num(first, posinf=samples.history_mask.shape[1] - 1).astype(int)
    start = np.take_along_axis(samples.history_heading, first[:, None], 1)[:, 0]
    straight = np.abs(wrap_angle(start)) <= np.deg2rad(max_history_turn_deg)
    return turning(samples, min_turn_deg) & straight


def scene_samples(scene: Scene, config: PredictionConfig, seed: int = 0) -> PredictionSamples | None:
    """The prediction samples of one scene (None when it has none).

    A pose qualifies when its whole history is valid and at least ``min_future`` future steps are
    valid; future steps past the end of the log or invalid are masked, never invented.
    """
    tracks = scene.tracks
    hist, fut, step = config.history_steps, config.future_steps, config.step
    poses = []
    for p in config.sampler.poses(tracks):
        t0 = p.time_index - hist * step
        if t0 < 0 or not tracks.valid[p.track_index, t0 : p.time_index + 1 : step].all():
            continue
        fut_t = p.time_index + step * np.arange(1, fut + 1)
        inside = fut_t < tracks.num_steps
        valid = inside & tracks.valid[p.track_index, np.minimum(fut_t, tracks.num_steps - 1)]
        if valid.sum() >= config.min_future:
            poses.append(p)
    if config.max_per_scene is not None and len(poses) > config.max_per_scene:
        rng = np.random.default_rng(seed)
        keep = np.sort(rng.choice(len(poses), config.max_per_scene, replace=False))
        poses = [poses[k] for k in keep]
    patches = [(p, patch) for p, patch in zip(poses, patches_at(scene, poses, config.patch)) if len(patch)]
    if not patches:
        return None
    rows = []
    for pose, _ in patches:
        a, t = pose.track_index, pose.time_index
        hist_t = t + step * np.arange(-hist, 1)
        fut_t = t + step * np.arange(1, fut + 1)
        fut_mask = fut_t < tracks.num_steps
        fut_t = np.minimum(fut_t, tracks.num_steps - 1)
        fut_mask &= tracks.valid[a, fut_t]
        future = to_local(tracks.position[a, fut_t], pose.origin, pose.heading)
        future_heading = wrap_angle(tracks.heading[a, fut_t] - pose.heading)
        rows.append(
            (
                to_local(tracks.position[a, hist_t], pose.origin, pose.heading),
                wrap_angle(tracks.heading[a, hist_t] - pose.heading),
                tracks.valid[a, hist_t],
                np.where(fut_mask[:, None], future, 0.0),
                np.where(fut_mask, future_heading, 0.0),
                fut_mask,
            )
        )
    batch = stack_patches([patch for _, patch in patches])
    history, history_heading, history_mask, future, future_heading, future_mask = (
        np.stack(col) for col in zip(*rows)
    )
    return PredictionSamples(
        gt=batch.points.astype(np.float32),
        gt_mask=batch.mask,
        classes=np.where(batch.mask, batch.classes, 0),
        history=history.astype(np.float32),
        history_heading=history_heading.astype(np.float32),
        history_mask=history_mask,
        future=future.astype(np.float32),
        future_heading=future_heading.astype(np.float32),
        future_mask=future_mask,
        scenes=np.full(len(patches), scene.name),
    )


def concatenate_samples(parts: Sequence[PredictionSamples]) -> PredictionSamples:
    """One set from several (element slots padded to the largest N).

    Raises:
        ValueError: ``parts`` is empty.
    """
    if not parts:
        raise ValueError("parts must hold at least one PredictionSamples")
    n = max(p.gt.shape[1] for p in parts)

    def pad(a: np.ndarray) -> np.ndarray:
        width = [(0, 0), (0, n - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
        return np.pad(a, width)

    out = {}
    for key in PredictionSamples.__dataclass_fields__:
        values = [getattr(p, key) for p in parts]
        if key in ("gt", "gt_mask", "classes"):
            values = [pad(v) for v in values]
        out[key] = np.concatenate(values)
    return PredictionSamples(**out)


def prediction_samples(
    refs: Sequence[SceneRef], config: PredictionConfig | None = None, seed: int = 0
) -> PredictionSamples:
    """Prediction samples of every scene in ``refs``, stacked.

    Raises:
        ValueError: no scene yields a sample.
    """
    config = config or PredictionConfig()
    parts = []
    for i, ref in enumerate(refs):
        part = scene_samples(ref.load(), config, seed=seed + i)
        log.info("  %-28s %5d samples", ref.name, 0 if part is None else len(part))
        if part is not None:
            parts.append(part)
    if not parts:
        raise ValueError(f"no prediction samples in {[r.name for r in refs]}: no moving vehicle qualifies")
    return concatenate_samples(parts)
