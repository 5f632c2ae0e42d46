"""Result files read and written back, online-to-ground-truth matching, and the training pairs."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mapdiffusion.data.result_files import (
    ResultFileError,
    read_ground_truth,
    read_result_file,
    write_result_file,
)
from mapdiffusion.evaluation.matching import align_target, match_elements
from mapdiffusion.training import DataSpec, pairs_from_files, pairs_from_folder

from .conftest import write_pair


@pytest.mark.parametrize("layout", ["streammapnet", "maptr"])
def test_read_and_write_back_keep_every_field(tmp_path, layout):
    on, gt = write_pair(tmp_path, 3, layout)
    result = read_result_file(on)
    assert result.layout.value == layout
    truth = read_ground_truth(gt, layout)
    assert set(truth) == set(result.samples)
    moved = {t: [p + 1.0 for p in s.points] for t, s in result.samples.items()}
    write_result_file(result, tmp_path / "out.json", moved)
    raw_in, raw_out = json.loads(on.read_text()), json.loads((tmp_path / "out.json").read_text())
    assert raw_out["meta"] == raw_in["meta"]
    again = read_result_file(tmp_path / "out.json")
    for t, s in again.samples.items():
        np.testing.assert_array_equal(np.stack(s.points), np.stack(moved[t]))
        np.testing.assert_array_equal(s.scores, result.samples[t].scores)


def test_maptr_ground_truth_file(tmp_path):
    gts = {"GTs": [{"sample_token": "a", "vectors": [{"pts": [[0, 0], [1, 0]], "pts_num": 2, "type": 2}]}]}
    (tmp_path / "gt.json").write_text(json.dumps(gts))
    truth = read_ground_truth(tmp_path / "gt.json")
    assert list(truth) == ["a"] and int(truth["a"].classes[0]) == 1  # MapTR 2 = boundary


@pytest.mark.parametrize(
    "results, field",
    [
        ({"a": {"vectors": [[[0, 0], [1, 1]]], "labels": [7], "scores": [1.0]}}, "results.a.labels[0]"),
        ({"a": {"vectors": [[[0, 0]]], "labels": [1], "scores": [1.0]}}, "results.a.vectors[0]"),
        (
            {"a": {"vectors": [[[0, 0], [float("nan"), 1]]], "labels": [1], "scores": [1.0]}},
            "results.a.vectors[0]",
        ),
        ({"a": {"vectors": [[[0, 0], [1, 1]]], "labels": [1]}}, "results.a.scores"),
        ({"a": {"vectors": [[[0, 0], [1, 1]]], "labels": [1, 2], "scores": [1.0]}}, "results.a"),
        ({"a": [{"pts": [[0, 0], [1, 1]]}]}, "results.a[0]"),
        ({"a": [{"pts": "xy", "type": 0, "confidence_level": 1}]}, "results.a[0].pts"),
    ],
)
def test_bad_result_files_name_the_field(tmp_path, results, field):
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"results": results}))
    with pytest.raises(ResultFileError, match=str(path)) as err:
        read_result_file(path)
    assert err.value.field == field


def test_not_json_or_no_results(tmp_path):
    path = tmp_path / "r.json"
    path.write_text('{"results": [1')
    with pytest.raises(ResultFileError, match="not valid JSON"):
        read_result_file(path)
    path.write_text('{"res": {}}')
    with pytest.raises(ResultFileError, match="'results'"):
        read_result_file(path)


def test_matching_pairs_by_class_and_distance():
    line = np.stack([np.linspace(0, 10, 20), np.zeros(20)], -1)
    gt = [line, line + [0, 3.5], line + [0, 30]]
    online = [gt[1][::-1] + 0.2, gt[0] + 0.1, line + [0, -60]]  # reversed, shifted, far away
    m = match_elements(online, np.array([0, 0, 0]), gt, np.array([0, 0, 0]))
    assert m.online_to_gt.tolist() == [1, 0, -1] and m.missed.tolist() == [2]
    assert m.num_false_positives == 1 and m.num_missed == 1
    other = match_elements(online[:1], np.array([1]), gt[1:2], np.array([0]))  # another class never matches
    assert other.online_to_gt.tolist() == [-1]
    aligned = align_target(online[0], gt[1])
    np.testing.assert_allclose(aligned, gt[1][::-1], atol=1e-9)  # oriented like the online element


def test_align_target_finds_a_ring_start():
    t = np.linspace(0, 2 * np.pi, 17)
    ring = np.stack([np.cos(t), np.sin(t)], -1) * 4
    online = np.roll(ring[:-1], 5, axis=0)
    online = np.concatenate([online, online[:1]])
    np.testing.assert_allclose(align_target(online, ring), online, atol=1e-9)


def test_pairs_from_files_match_the_shuffled_elements(tmp_path):
    on, gt = write_pair(tmp_path, 6)
    pairs = pairs_from_files(DataSpec(online=str(on), ground_truth=str(gt)))
    report = pairs.report
    assert report["samples"] == 6 and report["matched"] == int(pairs.mask.sum()) > 0
    err = np.linalg.norm(pairs.online - pairs.gt, axis=-1).mean(-1)[pairs.mask]
    assert np.median(err) < 2.0  # each online element is paired with its own (reversed-order) source
    train, val = pairs.split(0.3, seed=0)
    assert val is not None and not set(train.groups) & set(val.groups)


def test_pairs_from_files_without_shared_tokens(tmp_path):
    on, _ = write_pair(tmp_path, 2)
    other = tmp_path / "gt2.json"
    other.write_text(json.dumps({"results": {"zzz": {"vectors": [], "labels": []}}}))
    with pytest.raises(ValueError, match="none of the 2 sample tokens"):
        pairs_from_files(DataSpec(online=str(on), ground_truth=str(other)))


def _data_writers():
    spec = importlib.util.spec_from_file_location(
        "data_fixtures", Path(__file__).parents[1] / "data" / "conftest.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pairs_from_a_data_folder(tmp_path):
    writers = _data_writers()
    root = tmp_path / "data"
    writers.write_womd(root / "womd" / "tfrecord-00000-of-00001_feedc0ffee123456.json.gz")
    writers.write_scenarionet(root / "nuscenes_mini" / "sd_nuscenes_v1.0-mini_scene-9999.pkl")
    pairs = pairs_from_folder(DataSpec(root=str(root), draws=2), tmp_path / "cache")
    assert pairs.report["scenes"] == 2 and len(pairs) == 2 * pairs.report["patches"]
    assert len(np.unique(pairs.groups)) == 2
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no scene"):
        pairs_from_folder(DataSpec(root=str(tmp_path / "empty"), draws=1), tmp_path / "cache")


def test_a_data_folder_is_capped_at_max_patches_and_the_validation_metric_ignores_padding(tmp_path):
    from mapdiffusion import MapDiffusion
    from mapdiffusion.training import load_train_config
    from mapdiffusion.training.pairs import TrainingPairs
    from mapdiffusion.training.trainer import validation_metric

    writers = _data_writers()
    root = tmp_path / "data"
    writers.write_womd(root / "womd" / "tfrecord-00000-of-00001_feedc0ffee123456.json.gz")
    writers.write_scenarionet(root / "nuscenes_mini" / "sd_nuscenes_v1.0-mini_scene-9999.pkl")
    whole = pairs_from_folder(DataSpec(root=str(root), draws=1, max_patches=None), tmp_path / "cache")
    capped = pairs_from_folder(DataSpec(root=str(root), draws=1, max_patches=3), tmp_path / "cache")
    assert capped.report["patches_available"] == whole.report["patches"] > 3 == capped.report["patches"]
    assert len(capped) == 3 and len(capped.patches) == 3
    # every capped patch is one of the folder's, in the folder's order
    rows = [int(np.flatnonzero((whole.patches.gt == g).all(axis=(1, 2, 3)))[0]) for g in capped.patches.gt]
    assert rows == sorted(rows)
    # the same pairs with ten more empty slots per map score the same
    model = MapDiffusion(
        load_train_config(None, ['data.root="x"', "model.hidden_dim=16", "model.trust=false"]).model.build()
    )
    with torch.no_grad():
        for p in model.denoiser.parameters():
            p.normal_(0, 0.05)
    pad = lambda a: np.concatenate([a, np.zeros((len(a), 10, *a.shape[2:]), a.dtype)], 1)  # noqa: E731
    padded = TrainingPairs(
        *(pad(getattr(whole, f)) for f in ("online", "gt", "mask", "classes")), whole.groups, {}
    )
    got, want = validation_metric(model, padded, batch=2), validation_metric(model, whole, batch=2)
    assert got["val_l2_m"] != got["val_online_l2_m"]
    for k in want:
        assert abs(got[k] - want[k]) < 1e-5
