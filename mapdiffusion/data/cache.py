"""An on-disk cache of sampled patches, so repeated runs do not re-read the raw files.

Entries are ``.npz`` files (no pickle) under a cache folder, keyed by a SHA-256 of the scene
name, every source file's resolved path, modification time and size, the
:class:`~mapdiffusion.data.patches.PatchConfig`, the
:class:`~mapdiffusion.data.sampling.PoseSampler` and :data:`CACHE_VERSION`. Touching or replacing
a source file, or changing a setting, gives a new key; stale entries are simply never read.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from mapdiffusion.data.discover import SceneRef
from mapdiffusion.data.patches import MapPatch, PatchConfig
from mapdiffusion.data.sampling import PoseSampler, sample_patches

logger = logging.getLogger(__name__)

CACHE_VERSION = 1
"""Bumped whenever readers or patch extraction change what they produce."""


def cache_key(ref: SceneRef, config: PatchConfig, sampler: PoseSampler) -> str:
    """The hex SHA-256 that names the cache entry of ``ref`` under these settings.

    Raises:
        FileNotFoundError: a source file of ``ref`` is missing.
    """
    files = []
    for path in ref.files:
        stat = Path(path).stat()
        files.append([str(Path(path).resolve()), stat.st_mtime_ns, stat.st_size])
    payload = {
        "version": CACHE_VERSION,
        "scene": ref.name,
        "files": files,
        "config": config.to_dict(),
        "sampler": sampler.to_dict(),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def save_patches(path: str | Path, patches: list[MapPatch]) -> None:
    """Write patches to one ``.npz`` (atomically: a temporary file is renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    num_points = patches[0].points.shape[1] if patches else 0
    arrays = {
        "points": np.concatenate([p.points for p in patches]) if patches else np.zeros((0, 0, 2), np.float32),
        "classes": np.concatenate([p.classes for p in patches]) if patches else np.zeros(0, np.int64),
        "mask": np.concatenate([p.mask for p in patches]) if patches else np.zeros(0, bool),
        "counts": np.array([len(p) for p in patches], dtype=np.int64),
        "origins": np.array([p.origin for p in patches], dtype=np.float64).reshape(-1, 2),
        "headings": np.array([p.heading for p in patches], dtype=np.float64),
        "scenes": np.array([p.scene for p in patches], dtype=np.str_),
        "time_indices": np.array([p.time_index for p in patches], dtype=np.int64),
        "track_indices": np.array([p.track_index for p in patches], dtype=np.int64),
        "num_points": np.array(num_points),
    }
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_patches(path: str | Path) -> list[MapPatch]:
    """Read patches written by :func:`save_patches`."""
    with np.load(path, allow_pickle=False) as data:
        counts = data["counts"]
        bounds = np.concatenate([[0], np.cumsum(counts)])
        num_points = int(data["num_points"])
        points = data["points"].reshape(-1, num_points, 2) if len(counts) else data["points"]
        return [
            MapPatch(
                points=points[bounds[b] : bounds[b + 1]],
                classes=data["classes"][bounds[b] : bounds[b + 1]],
                mask=data["mask"][bounds[b] : bounds[b + 1]],
                origin=data["origins"][b],
                heading=float(data["headings"][b]),
                scene=str(data["scenes"][b]),
                time_index=int(data["time_indices"][b]),
                track_index=int(data["track_indices"][b]),
            )
            for b in range(len(counts))
        ]


def cached_patches(
    ref: SceneRef,
    cache_dir: str | Path,
    config: PatchConfig | None = None,
    sampler: PoseSampler | None = None,
) -> list[MapPatch]:
    """:func:`~mapdiffusion.data.sampling.sample_patches` of a scene, read from the cache when an
    entry for these files and settings exists, computed and stored otherwise.

    Args:
        ref: the scene on disk (from :func:`~mapdiffusion.data.discover.discover_scenes`).
        cache_dir: folder of the cache; created when missing.
        config: patch settings (defaults when None).
        sampler: pose settings (defaults when None).
    """
    config = config or PatchConfig()
    sampler = sampler or PoseSampler()
    path = Path(cache_dir) / f"{ref.name.replace(':', '_')}-{cache_key(ref, config, sampler)[:24]}.npz"
    if path.exists():
        logger.debug("patch cache hit %s", path)
        return load_patches(path)
    patches = sample_patches(ref.load(), config, sampler)
    save_patches(path, patches)
    logger.debug("patch cache stored %s (%d patches)", path, len(patches))
    return patches
