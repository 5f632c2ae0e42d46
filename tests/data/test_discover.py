"""Scene discovery over a data root, synthetic and real (through a symlinked copy)."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.data.discover import SourceKind, discover_scenes, find_scene, load_scenes

pytest.importorskip("pyarrow")


def test_synthetic_root_lists_and_loads_every_kind(synthetic_root):
    refs = discover_scenes(synthetic_root)
    assert [r.name for r in refs] == [
        "av2-forecasting:22222222",
        "av2-sensor:11111111",
        "commonroad:SYN-1_1_T-1",
        "nuscenes:9999",
        "womd:tfrecord-00000-of-00001_feedc0ffee123456",
    ]
    assert {r.kind for r in refs} == set(SourceKind)
    assert all(f.exists() for r in refs for f in r.files)
    scenes = load_scenes(synthetic_root)
    assert [s.name for s in scenes] == [r.name for r in refs]
    assert all(s.tracks.num_agents > 0 and len(s.map) > 0 for s in scenes)


def test_names_grow_when_short_ids_collide(synthetic_root, synth):
    sensor = synthetic_root / "av2" / "sensor"
    synth.write_av2_sensor_log(sensor / "11111111-ffff-0000-0000-000000000009")
    names = [r.name for r in discover_scenes(synthetic_root) if r.kind == SourceKind.AV2_SENSOR]
    assert names == [
        "av2-sensor:11111111-aaaa-bbbb-cccc-000000000001",
        "av2-sensor:11111111-ffff-0000-0000-000000000009",
    ]


def test_incomplete_logs_are_skipped_and_lookups_are_strict(synthetic_root, caplog):
    (synthetic_root / "av2" / "sensor" / "33333333-x").mkdir()
    (synthetic_root / "av2" / "sensor" / "33333333-x" / "city_SE3_egovehicle.feather").write_bytes(b"")
    refs = discover_scenes(synthetic_root)
    assert "33333333" not in " ".join(r.name for r in refs) and "skipping" in caplog.text
    assert find_scene(refs, "nuscenes:99").name == "nuscenes:9999"
    assert find_scene(refs, "av2-sensor:11111111-aaaa").name == "av2-sensor:11111111"  # full id
    with pytest.raises(KeyError, match="5 scenes match"):
        find_scene(refs, "")
    with pytest.raises(FileNotFoundError):
        discover_scenes(synthetic_root / "missing")


def test_womd_files_are_found_in_subfolders_as_json_or_json_gz(synthetic_root, synth):
    folder = synthetic_root / "womd_extra" / "validation"
    synth.write_womd(folder / "tfrecord-00009-of-00150_77.json", synth.womd_dict("old"))
    refs = [r for r in discover_scenes(synthetic_root) if r.kind == SourceKind.WOMD]
    assert [r.name for r in refs] == [
        "womd:tfrecord-00000-of-00001_feedc0ffee123456",
        "womd:tfrecord-00009-of-00150_77",
    ]
    assert [r.full_id for r in refs] == [r.name for r in refs]  # no ".json" left in the id
    assert refs[1].files == (folder / "tfrecord-00009-of-00150_77.json",)
    scene = find_scene(refs, "womd:tfrecord-00009").load()
    assert scene.name == "womd:tfrecord-00009-of-00150_77" and scene.attributes["heading_unit"] == "deg"
    # the same scene twice (gzipped and not) is refused
    synth.write_womd(folder / "tfrecord-00009-of-00150_77.json.gz", synth.womd_dict("old"))
    with pytest.raises(ValueError, match="not unique"):
        discover_scenes(synthetic_root)


@pytest.mark.realdata
def test_real_layout_names(shared_data):
    refs = discover_scenes(shared_data)
    womd = [r.name for r in refs if r.kind == SourceKind.WOMD]
    files = sorted((shared_data / "womd").glob("*.json.gz"))
    assert womd == sorted(f"womd:{p.name.removesuffix('.json.gz')}" for p in files) and len(womd) == 219
    names = [r.name for r in refs if r.kind != SourceKind.WOMD]
    assert names == [
        "av2-forecasting:0a1e6f0a",
        "av2-sensor:7fab2350",
        "av2-sensor:adcf7d18",
        "commonroad:USA_US101-3_3_T-1",
        "commonroad:USA_US101-4_1_T-1",
        "nuscenes:0061",
        "nuscenes:0103",
        "nuscenes:0553",
        "nuscenes:0655",
        "nuscenes:0757",
        "nuscenes:0796",
    ]


@pytest.mark.realdata
def test_a_symlinked_copy_of_the_layout_is_found_and_loads_the_same(shared_data, tmp_path, real_scenes):
    log = next((shared_data / "av2" / "sensor").glob("adcf7d18*"))
    pkl = next((shared_data / "nuscenes_mini").glob("*scene-0757.pkl"))
    root = tmp_path / "other"
    (root / "av2" / "sensor").mkdir(parents=True)
    (root / "nuscenes_mini").mkdir()
    (root / "av2" / "sensor" / log.name).symlink_to(log, target_is_directory=True)
    (root / "nuscenes_mini" / pkl.name).symlink_to(pkl)
    refs = discover_scenes(root)
    assert [r.name for r in refs] == ["av2-sensor:adcf7d18", "nuscenes:0757"]
    for ref in refs:
        copy, original = ref.load(), real_scenes[ref.name]
        assert copy.map.frame == original.map.frame and len(copy.map) == len(original.map)
        assert all(
            np.array_equal(a, b) for a, b in zip(copy.map.elements, original.map.elements, strict=True)
        )
        assert copy.tracks.track_ids == original.tracks.track_ids
        assert np.array_equal(copy.tracks.position, original.tracks.position)
