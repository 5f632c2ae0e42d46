"""The on-disk patch cache: round trip, hits skip the readers, keys follow file bytes and settings."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from mapdiffusion.data import cache
from mapdiffusion.data.discover import SceneRef, discover_scenes
from mapdiffusion.data.patches import PatchConfig
from mapdiffusion.data.sampling import PoseSampler


@pytest.fixture
def ref(synthetic_root) -> SceneRef:
    (found,) = [r for r in discover_scenes(synthetic_root) if r.name.startswith("nuscenes")]
    return found


def test_round_trip_keeps_every_field(tmp_path, ref):
    patches = cache.sample_patches(ref.load(), PatchConfig(), PoseSampler(stride=3))
    assert patches
    cache.save_patches(tmp_path / "p.npz", patches)
    back = cache.load_patches(tmp_path / "p.npz")
    assert len(back) == len(patches)
    for a, b in zip(patches, back, strict=True):
        assert np.array_equal(a.points, b.points) and np.array_equal(a.classes, b.classes)
        assert np.array_equal(a.mask, b.mask) and np.array_equal(a.origin, b.origin)
        assert (a.heading, a.scene, a.time_index, a.track_index) == (
            b.heading,
            b.scene,
            b.time_index,
            b.track_index,
        )
    cache.save_patches(tmp_path / "empty.npz", [])
    assert cache.load_patches(tmp_path / "empty.npz") == []


def test_second_call_is_served_from_disk(tmp_path, ref, monkeypatch):
    first = cache.cached_patches(ref, tmp_path / "cache")
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1

    def no_reading(self):
        raise AssertionError("the raw files were read despite a cache entry")

    monkeypatch.setattr(SceneRef, "load", no_reading)
    second = cache.cached_patches(ref, tmp_path / "cache")
    assert [p.points.tobytes() for p in first] == [p.points.tobytes() for p in second]


def test_key_follows_the_files_bytes_and_the_settings(tmp_path, ref):
    config, sampler = PatchConfig(), PoseSampler()
    key = cache.cache_key(ref, config, sampler)
    assert key == cache.cache_key(ref, PatchConfig(), PoseSampler())
    assert key != cache.cache_key(ref, PatchConfig(num_points=10), sampler)
    assert key != cache.cache_key(ref, config, PoseSampler(stride=3))
    # a copy elsewhere, with other times, keeps the key; a changed byte gives a new one
    copies = []
    for i, path in enumerate(ref.files):
        copy = tmp_path / str(i) / path.name
        copy.parent.mkdir()
        copy.write_bytes(path.read_bytes())
        stat = copy.stat()
        os.utime(copy, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
        copies.append(copy)
    moved = dataclasses.replace(ref, path=tmp_path, files=tuple(copies))
    assert cache.cache_key(moved, config, sampler) == key
    with open(copies[0], "ab") as f:
        f.write(b" ")
    assert cache.cache_key(moved, config, sampler) != key
    assert cache.cache_key(ref, config, sampler) == key
