"""The benchmark split."""

from __future__ import annotations

from pathlib import Path

import pytest

from mapdiffusion.data.discover import SceneRef, SourceKind
from mapdiffusion.data.splits import BENCHMARK_SPLIT, Split, split_of, split_scenes, womd_split


def _ref(name, kind, stem):
    return SceneRef(name, kind, Path("/nonexistent") / stem, ())


REFS = [
    _ref("av2-sensor:7fab2350", SourceKind.AV2_SENSOR, "7fab2350-7eaf"),
    _ref("av2-sensor:adcf7d18", SourceKind.AV2_SENSOR, "adcf7d18-0510"),
    _ref("av2-forecasting:0a1e6f0a", SourceKind.AV2_FORECASTING, "0a1e6f0a-1817"),
    *[
        _ref(f"nuscenes:{i}", SourceKind.NUSCENES, f"sd_x_scene-{i}")
        for i in ("0061", "0103", "0553", "0655", "0757", "0796")
    ],
    _ref("commonroad:USA_US101-3_3_T-1", SourceKind.COMMONROAD, "USA_US101-3_3_T-1"),
]


def test_split_membership():
    train = [r.name for r in split_scenes(REFS, "train")]
    test = [r.name for r in split_scenes(REFS, Split.TEST)]
    assert train == [
        "av2-sensor:7fab2350",
        "nuscenes:0061",
        "nuscenes:0103",
        "nuscenes:0553",
        "nuscenes:0655",
    ]
    assert test == [
        "av2-sensor:adcf7d18",
        "av2-forecasting:0a1e6f0a",
        "nuscenes:0757",
        "nuscenes:0796",
    ]
    assert not set(train) & set(test)
    assert split_of(REFS[-1]) is None and split_of(REFS[0]) == Split.TRAIN


def test_missing_scenes_raise_unless_not_strict():
    with pytest.raises(ValueError, match="'nuscenes:0757' matches 0 scenes"):
        split_scenes([r for r in REFS if r.name != "nuscenes:0757"], "test")
    assert len(split_scenes(REFS[:1], "test", strict=False)) == 0
    assert sum(map(len, BENCHMARK_SPLIT.values())) == 9


@pytest.mark.realdata
def test_real_split_is_complete(shared_data):
    from mapdiffusion.data.discover import discover_scenes

    refs = discover_scenes(shared_data)
    assert len(split_scenes(refs, "train", womd=False)) == 5
    assert len(split_scenes(refs, "test", womd=False)) == 4


WOMD = [_ref(f"womd:tfrecord-{i:05d}-of-00150_{i}", SourceKind.NUSCENES, f"w{i}") for i in range(200)]


def test_womd_scenes_split_by_id_into_train_val_test():
    refs = REFS + WOMD
    parts = {s: [r.name for r in split_scenes(refs, s)] for s in Split}
    womd = {s: [n for n in names if n.startswith("womd:")] for s, names in parts.items()}
    # every WOMD scene in exactly one split, about 70 / 10 / 20 %
    assert sorted(sum(womd.values(), [])) == sorted(r.name for r in WOMD)
    assert 110 <= len(womd[Split.TRAIN]) <= 170 and 8 <= len(womd[Split.VAL]) <= 35
    assert 20 <= len(womd[Split.TEST]) <= 60
    # the places keep their split and come first; validation has no place
    assert parts[Split.TRAIN][:5] == list(BENCHMARK_SPLIT[Split.TRAIN])
    assert parts[Split.VAL] == womd[Split.VAL]
    # the rule depends on the scene alone, not on which other scenes are present
    alone = [split_of(r) for r in WOMD]
    assert alone == [womd_split(r.name) for r in WOMD]
    assert [r.name for r in split_scenes(WOMD[::-1], "test", strict=False)] == womd[Split.TEST]
    assert split_scenes(refs, "train", womd=False) == split_scenes(REFS, "train")


def test_womd_split_names_its_argument():
    with pytest.raises(ValueError, match="womd:<id>"):
        womd_split("nuscenes:0061")


@pytest.mark.realdata
def test_real_womd_split_counts(shared_data):
    from mapdiffusion.data.discover import discover_scenes

    refs = [r for r in discover_scenes(shared_data) if r.name.startswith("womd:")]
    if not refs:
        pytest.skip("no WOMD scenes under the data folder")
    counts = {s: len(split_scenes(refs, s, strict=False)) for s in Split}
    assert counts == {Split.TRAIN: 150, Split.VAL: 29, Split.TEST: 40}
