"""The benchmark's train / validation / test split of the real scenes.

Two rules, one per kind of source:

* the named places (Argoverse 2, nuScenes), matched by name prefix in :data:`BENCHMARK_SPLIT`;
  they have no validation split (the map benchmark's place validation holds out training places
  of its own);
* the Waymo Open Motion scenes (``womd:*``), assigned by scene id with :func:`womd_split`: a hash
  of the file's name, so a scene's split never depends on which other files are present, and
  every sample of a scene lands in the same split. Of the 219 scenes in ``shared/data/womd``,
  150 are train, 29 validation and 40 test.

WOMD scenes are a different dataset from the named places, so no WOMD scene shares a place with
the av2 / nuScenes test places.
"""

from __future__ import annotations

import enum
import hashlib
from collections.abc import Sequence

from mapdiffusion.data.discover import SceneRef


class Split(str, enum.Enum):
    """Benchmark splits."""

    TRAIN = "train"
    VAL = "val"
    TEST = "test"


BENCHMARK_SPLIT: dict[Split, tuple[str, ...]] = {
    Split.TRAIN: (
        "av2-sensor:7fab2350",
        "nuscenes:0061",
        "nuscenes:0103",
        "nuscenes:0553",
        "nuscenes:0655",
    ),
    Split.TEST: (
        "av2-sensor:adcf7d18",
        "av2-forecasting:0a1e6f0a",
        "nuscenes:0757",
        "nuscenes:0796",
    ),
}
"""Scene-name prefixes of each split of the named places. No test drive overlaps a training
drive: the av2 logs are different Pittsburgh streets and Austin, nuScenes 0757 is in
Boston-Seaport but about 1 km from the nearest training ego path, and 0796 is in
Singapore-Queenstown, which training lacks."""

WOMD_PREFIX = "womd:"
WOMD_BUCKETS: dict[Split, range] = {
    Split.TEST: range(0, 2),
    Split.VAL: range(2, 3),
    Split.TRAIN: range(3, 10),
}
"""``sha256(scene id) mod 10`` buckets of each split: 20 % test, 10 % validation, 70 % train."""


def womd_split(name: str) -> Split:
    """The split of a WOMD scene from its id (the name after ``womd:``, the file name's stem).

    Raises:
        ValueError: ``name`` is not a WOMD scene name.
    """
    if not name.startswith(WOMD_PREFIX) or len(name) == len(WOMD_PREFIX):
        raise ValueError(f"name must be a WOMD scene name 'womd:<id>', got {name!r}")
    bucket = int(hashlib.sha256(name[len(WOMD_PREFIX) :].encode()).hexdigest(), 16) % 10
    return next(split for split, buckets in WOMD_BUCKETS.items() if bucket in buckets)


def _matches(ref: SceneRef, prefix: str) -> bool:
    return ref.name.startswith(prefix) or ref.full_id.startswith(prefix)


def split_of(ref: SceneRef) -> Split | None:
    """The split a scene belongs to, or None when it is in none."""
    if ref.name.startswith(WOMD_PREFIX):
        return womd_split(ref.name)
    for split, prefixes in BENCHMARK_SPLIT.items():
        if any(_matches(ref, p) for p in prefixes):
            return split
    return None


def split_scenes(
    refs: Sequence[SceneRef], split: Split | str, *, strict: bool = True, womd: bool = True
) -> list[SceneRef]:
    """The scenes of one split: the named places in the order of :data:`BENCHMARK_SPLIT`, then
    the WOMD scenes of the split (when ``womd``) sorted by name.

    Args:
        refs: scenes from :func:`~mapdiffusion.data.discover.discover_scenes`.
        split: ``"train"``, ``"val"`` or ``"test"`` (or a :class:`Split`).
        strict: raise when a listed place is missing or a prefix matches several scenes; when
            False, missing places are skipped (for data roots holding other logs). WOMD scenes
            are never required: a root without them simply has none.
        womd: include the WOMD scenes of the split.

    Raises:
        ValueError: ``strict`` and a prefix matches no scene or more than one; an unknown split.
    """
    split = Split(split)
    out = []
    for prefix in BENCHMARK_SPLIT.get(split, ()):
        hits = [r for r in refs if _matches(r, prefix)]
        if strict and len(hits) != 1:
            raise ValueError(
                f"split {split.value!r}: {prefix!r} matches {len(hits)} scenes, expected 1; "
                f"found {[r.name for r in refs]}"
            )
        out += hits
    if womd:
        out += sorted(
            (r for r in refs if r.name.startswith(WOMD_PREFIX) and womd_split(r.name) == split),
            key=lambda r: r.name,
        )
    return out
