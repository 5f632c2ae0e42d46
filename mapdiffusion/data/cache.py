"""An on-disk cache of sampled patches, so repeated runs do not re-read the raw files.

Entries are ``.npz`` files (no pickle) under a cache folder, keyed by a SHA-256 of the scene
name, the SHA-256 of every source file's bytes, the
:class:`~mapdiffusion.data.patches.PatchConfig`, the
:class:`~mapdiffusion.data.sampling.PoseSampler` and :data:`CACHE_VERSION`. Changing a source
file's bytes or a setting gives a new key, and stale entries are simply never read. A copy of the
data elsewhere, or a re-mount that only touches the files' times, keeps its entries. Each file is
hashed once per process while its path, inode, size and times stay the same, so tables shared by
many scenes cost one read.
An entry that is not what :func:`save_patches` writes raises
:class:`~mapdiffusion.data.errors.DataFormatError` naming the file and the array.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from mapdiffusion.data.discover import SceneRef
from mapdiffusion.data.errors import FILE_FIELD, DataFormatError, MissingFieldError, check_finite, describe
from mapdiffusion.data.patches import MapPatch, PatchConfig
from mapdiffusion.data.sampling import PoseSampler, sample_patches
from mapdiffusion.data.schema import ElementClass

logger = logging.getLogger(__name__)

CACHE_VERSION = 1
"""Bumped whenever readers or patch extraction change what they produce."""

_ARRAYS = {
    # name: (dtype kinds, shape; B = patches, M = elements of all patches)
    "points": ("fiu", None),  # (M, P, 2), checked against counts and num_points
    "classes": ("iu", ("M",)),
    "mask": ("b", ("M",)),
    "counts": ("iu", ("B",)),
    "origins": ("fiu", ("B", 2)),
    "headings": ("fiu", ("B",)),
    "scenes": ("U", ("B",)),
    "time_indices": ("iu", ("B",)),
    "track_indices": ("iu", ("B",)),
    "num_points": ("iu", ()),
}
"""The arrays of an entry, as :func:`save_patches` writes them."""
_UNREADABLE = (
    ValueError,
    EOFError,
    OSError,
    zipfile.BadZipFile,
    NotImplementedError,
    struct.error,
    OverflowError,
    RuntimeError,
)
"""What ``np.load`` raises on bytes that are not an npz of plain arrays (a truncated or corrupt zip,
one whose flags claim encryption (``RuntimeError``), a bad ``.npy`` header, pickled objects)."""


_DIGESTS: dict[tuple, str] = {}
"""File digests already taken in this process, by resolved path, inode, size, modification and
change times (``cp -p`` can restore a modification time; any write or rename sets the change time)."""


def file_digest(path: Path) -> str:
    """The hex SHA-256 of ``path``'s bytes (raises FileNotFoundError if it is missing)."""
    stat = path.stat()
    seen = (str(path.resolve()), stat.st_ino, stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns)
    if seen not in _DIGESTS:
        digest = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
        _DIGESTS[seen] = digest.hexdigest()
    return _DIGESTS[seen]


def cache_key(ref: SceneRef, config: PatchConfig, sampler: PoseSampler) -> str:
    """The hex SHA-256 that names the cache entry of ``ref`` under these settings.

    Raises:
        FileNotFoundError: a source file of ``ref`` is missing.
    """
    files = [file_digest(Path(path)) for path in ref.files]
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


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise DataFormatError(path, FILE_FIELD, "not an npz archive but a single array")
            missing = [name for name in _ARRAYS if name not in data.files]
            if missing:
                raise MissingFieldError(path, missing[0], f"missing: the entry lacks arrays {missing}")
            arrays = {name: data[name] for name in _ARRAYS}
    except (FileNotFoundError, DataFormatError):
        raise
    except _UNREADABLE as e:
        raise DataFormatError(path, FILE_FIELD, f"not a readable npz archive ({describe(e)})") from e
    counts = arrays["counts"]
    if counts.dtype.kind in "iu" and counts.ndim == 1 and (counts >= 0).all():
        sizes = {"B": len(counts), "M": int(counts.sum())}
    else:
        raise DataFormatError(
            path, "counts", f"expected (B,) non-negative integers, got {counts.dtype} {counts.shape}"
        )
    for name, (kinds, dims) in _ARRAYS.items():
        value = arrays[name]
        if value.dtype.kind not in kinds:
            raise DataFormatError(path, name, f"expected dtype kind {kinds!r}, got {value.dtype}")
        shape = None if dims is None else tuple(sizes.get(d, d) for d in dims)
        if shape is not None and value.shape != shape:
            raise DataFormatError(path, name, f"expected shape {shape}, got {value.shape}")
    num_points = int(arrays["num_points"])
    if sizes["B"]:
        if num_points < 0 or arrays["points"].size != sizes["M"] * num_points * 2:
            raise DataFormatError(
                path,
                "points",
                f"expected ({sizes['M']}, {num_points}, 2) points, got shape {arrays['points'].shape}",
            )
        arrays["points"] = arrays["points"].reshape(sizes["M"], num_points, 2)
    for name in ("points", "origins", "headings"):
        check_finite(arrays[name], path, name)
    unknown = sorted(set(arrays["classes"].tolist()) - {int(c) for c in ElementClass})
    if unknown:
        raise DataFormatError(path, "classes", f"holds {unknown}, which are not ElementClass values")
    return arrays


def load_patches(path: str | Path) -> list[MapPatch]:
    """Read patches written by :func:`save_patches`.

    Raises:
        FileNotFoundError: the file does not exist.
        DataFormatError: (a ``ValueError``) the file is not an npz archive of plain arrays, or an
            array is missing, of the wrong dtype or shape, or holds NaN/inf or unknown classes.
    """
    path = Path(path)
    data = _read_arrays(path)
    bounds = np.concatenate([[0], np.cumsum(data["counts"])])
    return [
        MapPatch(
            points=data["points"][bounds[b] : bounds[b + 1]],
            classes=data["classes"][bounds[b] : bounds[b + 1]],
            mask=data["mask"][bounds[b] : bounds[b + 1]],
            origin=data["origins"][b],
            heading=float(data["headings"][b]),
            scene=str(data["scenes"][b]),
            time_index=int(data["time_indices"][b]),
            track_index=int(data["track_indices"][b]),
        )
        for b in range(len(data["counts"]))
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
