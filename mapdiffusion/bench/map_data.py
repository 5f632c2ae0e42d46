"""Benchmark data: real map patches with agent-history tokens, and simulated online maps of them.

A :class:`PatchSet` is a padded stack of ground-truth patches (``(B, N, P, 2)`` metres in each
pose's frame) with the tracks observed in the patch over the past 2 s as condition tokens.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapdiffusion.data import PatchConfig, PoseSampler, SceneRef, cached_patches, stack_patches
from mapdiffusion.evaluation import is_closed
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
from mapdiffusion.geometry import to_local

log = logging.getLogger(__name__)

HISTORY_STEPS = 20
"""Past steps per agent token: 2 s at 10 Hz, the rate of every source used here."""
AGENT_SCALE = 15.0
"""Positions in agent tokens are divided by this (m), so the crop spans about ±2."""
AGENT_DIM = 3 * HISTORY_STEPS + 1
"""Per step ``(x, y, valid)``, then a vehicle flag."""


@dataclass
class PatchSet:
    """Ground-truth patches and their agent-history tokens.

    Shapes:
        gt ``(B, N, P, 2)`` float32 (m); mask ``(B, N)``; classes ``(B, N)`` (0 where padded);
        agents ``(B, M, AGENT_DIM)`` float32; agent_mask ``(B, M)``; scenes ``(B,)`` names.
    """

    gt: np.ndarray
    mask: np.ndarray
    classes: np.ndarray
    agents: np.ndarray
    agent_mask: np.ndarray
    scenes: np.ndarray

    def __len__(self) -> int:
        return len(self.gt)

    def subset(self, index: np.ndarray) -> PatchSet:
        return PatchSet(
            *(getattr(self, f)[index] for f in ("gt", "mask", "classes", "agents", "agent_mask", "scenes"))
        )


def agent_tokens(tracks, origin, heading, time_index: int, crop: PatchConfig, max_agents: int):
    """Tokens of the agents seen in the patch over the last :data:`HISTORY_STEPS` steps.

    An agent counts when one of its valid history positions lies inside the crop; its token holds
    its whole history in the patch frame. The ``max_agents`` nearest to the pose are kept.

    Returns:
        ``(tokens (max_agents, AGENT_DIM), mask (max_agents,))``.
    """
    from mapdiffusion.data import VEHICLE_TYPES

    start = max(0, time_index - HISTORY_STEPS + 1)
    steps = np.arange(start, time_index + 1)
    pos = to_local(tracks.position[:, steps], origin, heading)  # (A, S, 2)
    valid = tracks.valid[:, steps]
    (x0, x1), (y0, y1) = crop.x_range, crop.y_range
    inside = valid & (pos[..., 0] >= x0) & (pos[..., 0] <= x1) & (pos[..., 1] >= y0) & (pos[..., 1] <= y1)
    seen = np.flatnonzero(inside.any(1))
    last = np.where(valid[seen], np.arange(len(steps))[None], -1).max(1)
    dist = np.linalg.norm(pos[seen, last], axis=-1)
    seen = seen[np.argsort(dist, kind="stable")][:max_agents]
    tokens = np.zeros((max_agents, AGENT_DIM), np.float32)
    mask = np.zeros(max_agents, bool)
    pad = HISTORY_STEPS - len(steps)
    vehicle = np.isin(tracks.type, [int(t) for t in VEHICLE_TYPES])
    for k, a in enumerate(seen):
        hist = np.zeros((HISTORY_STEPS, 3), np.float32)
        hist[pad:, :2] = np.where(valid[a, :, None], pos[a] / AGENT_SCALE, 0.0)
        hist[pad:, 2] = valid[a]
        tokens[k, :-1] = hist.reshape(-1)
        tokens[k, -1] = float(vehicle[a])
        mask[k] = True
    return tokens, mask


def agent_polylines(tokens, mask, vehicles_only: bool = False):
    """The agent tokens' histories as polylines in metres (numpy or torch, as given).

    ``vehicles_only`` masks out every agent whose vehicle flag is off (a pedestrian's track says
    nothing about where the lanes are).

    Shapes:
        tokens ``(..., M, AGENT_DIM)``, mask ``(..., M)`` → points ``(..., M, HISTORY_STEPS, 2)``
        and their validity ``(..., M, HISTORY_STEPS)``.
    """
    hist = tokens[..., :-1].reshape(*tokens.shape[:-1], HISTORY_STEPS, 3)
    keep = mask & (tokens[..., -1] > 0.5) if vehicles_only else mask
    return hist[..., :2] * AGENT_SCALE, (hist[..., 2] > 0.5) & keep[..., None]


def end_kinds(
    gt: np.ndarray,
    mask: np.ndarray,
    crop: PatchConfig | None = None,
    join_m: float = 0.5,
    border_m: float = 0.05,
) -> np.ndarray:
    """Where each end of each open ground-truth element lies: 0 on the crop border, 1 joined to an
    end of another element (within ``join_m``), 2 free (neither). Closed rings and padding get -1.

    An end on the border or joined to another is fixed by the rest of the map: an online map
    that cuts it short leaves a gap there, which a refiner that reads other elements' ends can see.

    Shapes:
        gt ``(B, N, P, 2)`` m, mask ``(B, N)`` → ``(B, N, 2)`` int (start, end).
    """
    crop = crop or PatchConfig()
    (x0, x1), (y0, y1) = crop.x_range, crop.y_range
    ends = gt[:, :, [0, -1]]  # (B, N, 2, 2)
    ring = np.array([is_closed(e) for e in gt.reshape(-1, *gt.shape[2:])]).reshape(mask.shape)
    open_ = mask & ~ring
    x, y = ends[..., 0], ends[..., 1]
    border = (np.minimum(np.abs(x - x0), np.abs(x - x1)) < border_m) | (
        np.minimum(np.abs(y - y0), np.abs(y - y1)) < border_m
    )
    b, n = mask.shape
    flat = ends.reshape(b, 2 * n, 2)
    dist = np.linalg.norm(flat[:, :, None] - flat[:, None], axis=-1)  # (B, 2N, 2N)
    element = np.repeat(np.arange(n), 2)
    other = (element[:, None] != element[None, :])[None] & np.repeat(open_, 2, axis=1)[:, None, :]
    joined = (np.where(other, dist, np.inf).min(-1) < join_m).reshape(b, n, 2)
    kind = np.where(border, 0, np.where(joined, 1, 2))
    return np.where(open_[..., None], kind, -1)


def build_patch_set(
    refs: list[SceneRef],
    cache_dir: str | Path,
    config: PatchConfig | None = None,
    sampler: PoseSampler | None = None,
    max_agents: int = 32,
    max_patches_per_scene: int | None = None,
    seed: int = 0,
) -> PatchSet:
    """Patches of every scene in ``refs`` (cached on disk), with agent tokens, as one padded set."""
    config = config or PatchConfig()
    sampler = sampler or PoseSampler()
    rng = np.random.default_rng(seed)
    patches, tokens, masks = [], [], []
    for ref in refs:
        scene_patches = cached_patches(ref, cache_dir, config, sampler)
        if max_patches_per_scene is not None and len(scene_patches) > max_patches_per_scene:
            keep = np.sort(rng.choice(len(scene_patches), max_patches_per_scene, replace=False))
            scene_patches = [scene_patches[k] for k in keep]
        tracks = ref.load().tracks
        for p in scene_patches:
            tok, m = agent_tokens(tracks, p.origin, p.heading, p.time_index, config, max_agents)
            tokens.append(tok)
            masks.append(m)
        patches += scene_patches
        log.info("  %-28s %4d patches", ref.name, len(scene_patches))
    if not patches:
        raise ValueError("no patches: the scenes have no moving vehicles with poses")
    batch = stack_patches(patches)
    return PatchSet(
        gt=batch.points.astype(np.float32),
        mask=batch.mask,
        classes=np.where(batch.mask, batch.classes, 0),
        agents=np.stack(tokens),
        agent_mask=np.stack(masks),
        scenes=np.asarray(batch.scenes),
    )


def concatenate_patch_sets(parts: list[PatchSet]) -> PatchSet:
    """One set from several, element slots padded to the largest N (agent slots must agree).

    Raises:
        ValueError: ``parts`` is empty or their agent tokens differ in shape.
    """
    if not parts:
        raise ValueError("parts must hold at least one PatchSet")
    if len({p.agents.shape[1:] for p in parts}) != 1:
        raise ValueError(f"agent tokens must share a shape, got {[p.agents.shape[1:] for p in parts]}")
    n = max(p.gt.shape[1] for p in parts)

    def pad(a: np.ndarray) -> np.ndarray:
        return np.pad(a, [(0, 0), (0, n - a.shape[1])] + [(0, 0)] * (a.ndim - 2))

    return PatchSet(
        gt=np.concatenate([pad(p.gt) for p in parts]),
        mask=np.concatenate([pad(p.mask) for p in parts]),
        classes=np.concatenate([pad(p.classes) for p in parts]),
        agents=np.concatenate([p.agents for p in parts]),
        agent_mask=np.concatenate([p.agent_mask for p in parts]),
        scenes=np.concatenate([p.scenes for p in parts]),
    )


@dataclass
class OnlineSet:
    """Simulated online maps of a :class:`PatchSet`, index-aligned with its ground truth.

    ``online`` has the ground truth's N slots (false positives, when simulated, are appended
    after them); ``joint`` marks slots valid in both the ground truth and the online map;
    ``classes`` is the class of every online slot (a false positive takes its source's class).
    """

    online: np.ndarray
    online_mask: np.ndarray
    joint: np.ndarray
    classes: np.ndarray


def simulate(
    patches: PatchSet,
    severity: float,
    component: str = "all",
    seed: int = 0,
    false_positive_rate: float = 0.5,
) -> OnlineSet:
    """Online maps of every patch under one error condition (seeded).

    Evaluation includes false positives (``false_positive_rate`` per patch at severity 1) so that
    Chamfer AP sees them; per-element metrics score only the ground-truth slots.
    """
    config = OnlineErrorConfig(severity=severity, false_positive_rate=false_positive_rate)
    online, online_mask, info = simulate_online_map(
        patches.gt, patches.mask, config, rng=seed, component=component
    )
    n = patches.gt.shape[1]
    joint = patches.mask & online_mask[:, :n]
    source = np.clip(info.source_index, 0, None)
    classes = np.where(online_mask, np.take_along_axis(patches.classes, source, axis=1), 0)
    return OnlineSet(online.astype(np.float32), online_mask, joint, classes)


def training_draws(
    patches: PatchSet, num_draws: int, seed: int = 0, clean_fraction: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """``num_draws`` online maps per training patch under a mixture of error conditions.

    Each patch and draw gets its own condition: ``clean_fraction`` clean (severity 0, so the refiner
    learns to leave a correct map alone), 30 % one random component at severity ~U(0.25, 2), and the
    rest all components at severity ~U(0.25, 2). Only the N ground-truth slots are kept (no false
    positives).

    Returns:
        ``online (num_draws·B, N, P, 2)`` and ``joint mask (num_draws·B, N)``, draw-major.
    """
    if not 0.0 <= clean_fraction <= 0.7:
        raise ValueError(f"clean_fraction must lie in [0, 0.7], got {clean_fraction}")
    rng = np.random.default_rng(seed)
    components = ["offset", "rotation", "bending", "jitter", "truncation", "dropout"]
    n = patches.gt.shape[1]
    online = np.empty((num_draws,) + patches.gt.shape, np.float32)
    joint = np.empty((num_draws,) + patches.mask.shape, bool)
    for d in range(num_draws):
        for b in range(len(patches)):
            u = rng.random()
            severity = 0.0 if u < clean_fraction else float(rng.uniform(0.25, 2.0))
            component = str(rng.choice(components)) if clean_fraction <= u < clean_fraction + 0.3 else "all"
            config = OnlineErrorConfig(severity=severity, false_positive_rate=0.0)
            out, m, _ = simulate_online_map(
                patches.gt[b], patches.mask[b], config, rng=int(rng.integers(2**31)), component=component
            )
            online[d, b] = out[:n]
            joint[d, b] = patches.mask[b] & m[:n]
    return online.reshape((-1,) + patches.gt.shape[1:]), joint.reshape(-1, n)
