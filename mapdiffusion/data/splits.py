"""The benchmark's train/test split of the real scenes, matched by name prefix."""

from __future__ import annotations

import enum
from collections.abc import Sequence

from mapdiffusion.data.discover import SceneRef


class Split(str, enum.Enum):
    """Benchmark splits."""

    TRAIN = "train"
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
"""Scene-name prefixes of each split. No test drive overlaps a training drive: the av2 logs are
different Pittsburgh streets and Austin, nuScenes 0757 is in Boston-Seaport but about 1 km from
the nearest training ego path, and 0796 is in Singapore-Queenstown, which training lacks."""


def _matches(ref: SceneRef, prefix: str) -> bool:
    return ref.name.startswith(prefix) or ref.full_id.startswith(prefix)


def split_of(ref: SceneRef) -> Split | None:
    """The split a scene belongs to, or None when it is in neither."""
    for split, prefixes in BENCHMARK_SPLIT.items():
        if any(_matches(ref, p) for p in prefixes):
            return split
    return None


def split_scenes(refs: Sequence[SceneRef], split: Split | str, *, strict: bool = True) -> list[SceneRef]:
    """The scenes of one split, in the order of :data:`BENCHMARK_SPLIT`.

    Args:
        refs: scenes from :func:`~mapdiffusion.data.discover.discover_scenes`.
        split: ``Split.TRAIN``/``"train"`` or ``Split.TEST``/``"test"``.
        strict: raise when a listed scene is missing or a prefix matches several scenes; when
            False, missing scenes are skipped (for data roots holding other logs).

    Raises:
        ValueError: ``strict`` and a prefix matches no scene or more than one.
    """
    split = Split(split)
    out = []
    for prefix in BENCHMARK_SPLIT[split]:
        hits = [r for r in refs if _matches(r, prefix)]
        if strict and len(hits) != 1:
            raise ValueError(
                f"split {split.value!r}: {prefix!r} matches {len(hits)} scenes, expected 1; "
                f"found {[r.name for r in refs]}"
            )
        out += hits
    return out
