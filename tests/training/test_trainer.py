"""train-refiner end to end: a real SIGTERM and a resume that matches the uninterrupted run bit for
bit, two gloo processes that match one process on the doubled batch, and a refine round trip."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from mapdiffusion import MapDiffusion
from mapdiffusion.checkpoint import load_checkpoint, read_metadata, save_checkpoint
from mapdiffusion.data.result_files import read_result_file
from mapdiffusion.refine_file import refine_result_file
from mapdiffusion.training import load_train_config, train_refiner

from .conftest import write_pair

TINY = {"hidden_dim": 16, "depth": 1, "num_heads": 2, "neighbours": 4}
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _config(tmp_path: Path, model: dict, schedule: dict, samples: int = 8, val: float = 0.0) -> Path:
    on, gt = write_pair(tmp_path, samples)
    cfg = {
        "model": {**TINY, **model},
        "data": {"online": str(on), "ground_truth": str(gt), "val_fraction": val},
    }
    cfg["schedule"] = {"spread_steps": 4, **schedule}  # a short spread stage (a trust head's)
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(cfg))
    return path


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mapdiffusion", "train-refiner", "--no-progress", *args]


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    return load_file(str(folder / "refiner.safetensors"))


@pytest.mark.slow
def test_sigterm_then_resume_equals_the_uninterrupted_run(tmp_path):
    steps = 400
    cfg = _config(
        tmp_path,
        {"trust": True},
        {"steps": steps, "batch_size": 2, "val_every": 10, "checkpoint_every": 10_000},
        samples=10,
        val=0.2,
    )
    subprocess.run(_cli("--config", str(cfg), "--out", str(tmp_path / "whole")), env=ENV, check=True)
    proc = subprocess.Popen(_cli("--config", str(cfg), "--out", str(tmp_path / "cut")), env=ENV)
    metrics = tmp_path / "cut" / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not metrics.exists():
        time.sleep(0.02)  # the first validation row says the loop (and its signal handlers) runs
    assert proc.poll() is None, "the run finished before it could be stopped: raise steps"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 128 + signal.SIGTERM
    stopped_at = torch.load(tmp_path / "cut" / "state.pt", weights_only=False)["position"]["step"]
    assert 10 <= stopped_at < steps and not (tmp_path / "cut" / "refiner.safetensors").exists()
    subprocess.run(
        _cli("--config", str(cfg), "--out", str(tmp_path / "cut"), "--resume"), env=ENV, check=True
    )
    whole, cut = _weights(tmp_path / "whole"), _weights(tmp_path / "cut")
    assert whole.keys() == cut.keys()
    for k in whole:
        assert torch.equal(whole[k], cut[k]), k
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    total = steps + 4  # and the spread stage (_config's schedule)
    assert [r["step"] for r in rows] == [*range(10, total, 10), total]  # no step validated twice
    assert rows == [
        json.loads(line) for line in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()
    ]


def test_a_run_refuses_to_overwrite_and_resume_checks_its_config(tmp_path):
    cfg = load_train_config(_config(tmp_path, {}, {"steps": 4, "batch_size": 4, "val_every": 2}))
    train_refiner(cfg, tmp_path / "run", progress=False)
    meta = read_metadata(tmp_path / "run" / "refiner.safetensors")
    assert meta["extra"]["train_config"] == cfg.to_dict()
    with pytest.raises(FileExistsError, match="--resume"):
        train_refiner(cfg, tmp_path / "run", progress=False)
    other = load_train_config(tmp_path / "cfg.json", ["schedule.lr=0.01"])
    with pytest.raises(ValueError, match="another config"):
        train_refiner(other, tmp_path / "run", resume=True, progress=False)
    with pytest.raises(FileNotFoundError, match="no state.pt"):
        train_refiner(cfg, tmp_path / "fresh", resume=True, progress=False)


class _StopAt:
    """Stands in for the loop's signal flag: SIGTERM once ``step`` steps are done."""

    def __init__(self, step: int) -> None:
        self.left = step

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    @property
    def received(self):
        self.left -= 1
        return signal.SIGTERM if self.left == 0 else None


@pytest.mark.parametrize("stop_at", [3, 6])  # in the training, in the spread stage
def test_the_spread_stage_trains_the_spread_alone_and_resumes_bit_for_bit(tmp_path, monkeypatch, stop_at):
    from mapdiffusion.training import trainer

    sched = {"steps": 4, "spread_steps": 4, "batch_size": 2, "val_every": 100, "checkpoint_every": 100}
    cfg = load_train_config(_config(tmp_path, {"trust": True}, sched))
    short = load_train_config(tmp_path / "cfg.json", ["schedule.spread_steps=0"])
    assert train_refiner(cfg, tmp_path / "whole", progress=False).steps_done == 8
    assert train_refiner(short, tmp_path / "short", progress=False).steps_done == 4
    whole, before = _weights(tmp_path / "whole"), _weights(tmp_path / "short")
    moved = {k for k in whole if not torch.equal(whole[k], before[k])}
    # the spread, and the calibrator fitted after it on what the model returns
    assert moved and all(k.startswith(("trust.spread", "spread_calibrator.")) for k in moved), moved
    assert any(k.startswith("trust.spread") for k in moved)
    monkeypatch.setattr(trainer, "_Signals", lambda: _StopAt(stop_at))
    cut = train_refiner(cfg, tmp_path / "cut", progress=False)
    assert cut.stopped_by == signal.SIGTERM and cut.steps_done == stop_at
    monkeypatch.undo()
    assert train_refiner(cfg, tmp_path / "cut", resume=True, progress=False).steps_done == 8
    resumed = _weights(tmp_path / "cut")
    for k in whole:
        assert torch.equal(whole[k], resumed[k]), k


def test_a_state_written_before_the_spread_stage_resumes_and_then_runs_it(tmp_path, monkeypatch):
    from mapdiffusion.training import trainer

    sched = {"steps": 4, "batch_size": 2, "val_every": 100, "checkpoint_every": 100}
    path = _config(tmp_path, {"trust": True}, sched)
    raw = json.loads(path.read_text())
    del raw["schedule"]["spread_steps"]  # the config file of such a run: the field's default applies
    path.write_text(json.dumps(raw))
    cfg = load_train_config(path)
    monkeypatch.setattr(trainer, "_Signals", lambda: _StopAt(2))
    train_refiner(cfg, tmp_path / "old", progress=False)
    monkeypatch.undo()
    state = torch.load(tmp_path / "old" / "state.pt", weights_only=False)
    del state["config"]["schedule"]["spread_steps"], state["spread_optimizer"], state["spread_scheduler"]
    torch.save(state, tmp_path / "old" / "state.pt")
    done = train_refiner(cfg, tmp_path / "old", resume=True, progress=False)
    assert done.steps_done == 4 + cfg.schedule.spread_steps and done.refiner.exists()


def test_a_state_written_before_the_end_stage_resumes_into_a_model_with_one(tmp_path, monkeypatch):
    from mapdiffusion.training import trainer

    sched = {"steps": 4, "batch_size": 2, "val_every": 100, "checkpoint_every": 100, "spread_steps": 0}
    path = _config(tmp_path, {"trust": True, "end_stage": False}, sched)
    monkeypatch.setattr(trainer, "_Signals", lambda: _StopAt(2))
    train_refiner(load_train_config(path), tmp_path / "old", progress=False)
    monkeypatch.undo()
    raw = json.loads(path.read_text())
    del raw["model"]["end_stage"]  # the config file of such a run: the field's default (on) applies
    path.write_text(json.dumps(raw))
    state = torch.load(tmp_path / "old" / "state.pt", weights_only=False)
    del state["config"]["model"]["end_stage"]
    torch.save(state, tmp_path / "old" / "state.pt")
    cfg = load_train_config(path)
    assert cfg.model.end_stage
    done = train_refiner(cfg, tmp_path / "old", resume=True, progress=False)
    assert done.steps_done == 4 and load_checkpoint(done.refiner).end_stage is not None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_gloo_ranks_equal_one_process_on_the_doubled_batch(tmp_path):
    model = {"trust": False, "loss_reduction": "sum"}
    sched = {"steps": 4, "checkpoint_every": 2, "val_every": 100}
    (tmp_path / "a").mkdir()
    single = _config(tmp_path / "a", model, {**sched, "batch_size": 4})
    double = tmp_path / "b.json"
    raw = json.loads(single.read_text())
    raw["schedule"]["batch_size"] = 2
    double.write_text(json.dumps(raw))
    subprocess.run(_cli("--config", str(single), "--out", str(tmp_path / "one")), env=ENV, check=True)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--nnodes=1"]
    torchrun += [f"--master_port={_free_port()}", "-m", "mapdiffusion", "train-refiner", "--no-progress"]
    subprocess.run(
        [*torchrun, "--config", str(double), "--out", str(tmp_path / "two")], env=ENV, check=True, timeout=300
    )
    one, two = _weights(tmp_path / "one"), _weights(tmp_path / "two")
    torch.manual_seed(0)
    init = MapDiffusion(load_train_config(single).model.build()).state_dict()
    assert any(not torch.equal(one[k], init[k]) for k in one)  # the steps did move the weights
    for k in one:
        torch.testing.assert_close(two[k], one[k], rtol=1e-5, atol=1e-6)
    reloaded = load_checkpoint(tmp_path / "two" / "refiner.safetensors")  # rank 0's file loads in one process
    assert isinstance(reloaded, MapDiffusion)
    assert torch.load(tmp_path / "two" / "state.pt", weights_only=False)["position"]["data"]["world"] == 2


@pytest.mark.parametrize("layout", ["streammapnet", "maptr"])
def test_refine_with_a_fresh_refiner_returns_the_file_exactly(tmp_path, layout):
    on, _ = write_pair(tmp_path, 5, layout)
    cfg = load_train_config(None, ['data.root="x"', "model.trust=false"])
    save_checkpoint(MapDiffusion(cfg.model.build()), tmp_path / "fresh.safetensors")
    report = refine_result_file(
        tmp_path / "fresh.safetensors", on, tmp_path / "out.json", batch_size=2, progress=False
    )
    assert report["samples"] == 5
    assert json.loads((tmp_path / "out.json").read_text()) == json.loads(on.read_text())


def test_refine_writes_a_spread_and_refuses_without_a_head(tmp_path):
    on, _ = write_pair(tmp_path, 3)
    cfg = load_train_config(None, ['data.root="x"'])
    save_checkpoint(MapDiffusion(cfg.model.build()), tmp_path / "head.safetensors")
    refine_result_file(tmp_path / "head.safetensors", on, tmp_path / "out.json", spread=True, progress=False)
    raw = json.loads((tmp_path / "out.json").read_text())
    result = read_result_file(on)
    for token, sample in result.samples.items():
        spread = raw["results"][token]["spread"]
        assert [len(s) for s in spread] == [len(p) for p in sample.points]
        assert all(v > 0 for s in spread for v in s)
    bare = load_train_config(None, ['data.root="x"', "model.trust=false"])
    save_checkpoint(MapDiffusion(bare.model.build()), tmp_path / "bare.safetensors")
    with pytest.raises(ValueError, match="trust head"):
        refine_result_file(
            tmp_path / "bare.safetensors", on, tmp_path / "o.json", spread=True, progress=False
        )


def test_a_folder_run_fits_the_scene_gate_on_its_training_scenes_and_a_file_run_leaves_it_open(
    tmp_path, monkeypatch
):
    from mapdiffusion.bench.map_methods import fit_sets, stage_gain_labels
    from mapdiffusion.end_stage import EndStage, fit_end_stage
    from mapdiffusion.scene_gate import SceneGate, fit_scene_gate
    from mapdiffusion.training import DataSpec, pairs_from_folder, trainer

    from .test_files_and_pairs import _data_writers

    monkeypatch.setattr(trainer, "END_STAGE_STEPS", 40)  # the fit's steps do not change what is tested
    writers = _data_writers()
    root = tmp_path / "data"
    writers.write_womd(root / "womd" / "tfrecord-00000-of-00001_feedc0ffee123456.json.gz")
    writers.write_scenarionet(root / "nuscenes_mini" / "sd_nuscenes_v1.0-mini_scene-9999.pkl")
    sets = [f'data.root="{root}"', "data.draws=2", "data.val_fraction=0.5", "schedule.steps=3"]
    sets += [
        "schedule.spread_steps=3",
        *(f"model.{k}={v}" for k, v in TINY.items()),
    ]  # the stage freezes all but the spread
    result = train_refiner(load_train_config(None, sets), tmp_path / "run", progress=False)
    report = json.loads((tmp_path / "run" / "train_report.json").read_text())["scene_gate"]
    assert report["fitted"] and report["maps"] > 0
    assert {"val_open_truncated", "val_open_untruncated", "val_l2_m"} <= set(report)
    calibrator = json.loads((tmp_path / "run" / "train_report.json").read_text())["spread_calibrator"]
    assert calibrator["points"] > 0 and bool(load_checkpoint(result.refiner).spread_calibrator.fitted)
    gate = load_checkpoint(result.refiner).scene_gate
    assert bool(gate.fitted)
    # the same fit, by hand, on the simulated maps of the training scene alone
    pairs = pairs_from_folder(DataSpec(root=str(root), draws=2), tmp_path / "cache")
    train, val = pairs.split(0.5, 0)
    assert set(train.patches.scenes) == set(train.groups) and not set(val.patches.scenes) & set(train.groups)
    # the end stage first, on the same maps' ends; then the gate, on the maps it mends
    stage = load_checkpoint(result.refiner).end_stage
    sets = fit_sets(train.patches, seed=0, ends=True)
    assert bool(stage.fitted) and report["end_stage_ends"] == len(sets.end_moves) > 0
    by_hand = EndStage()
    fit_end_stage(by_hand, sets.end_features, sets.end_moves, 40, seed=0)
    for name, value in by_hand.state_dict().items():
        torch.testing.assert_close(stage.state_dict()[name], value)
    labels = stage_gain_labels(by_hand, sets)
    assert report["mended_share"] == pytest.approx(float(labels.float().mean()))
    expected = SceneGate()
    fit_scene_gate(expected, sets.gate_features, labels, seed=0)
    for name, value in expected.state_dict().items():
        torch.testing.assert_close(gate.state_dict()[name], value)
    # a folder with more patches than GATE_PATCHES fits on that many of them
    monkeypatch.setattr(trainer, "GATE_PATCHES", 2)
    model = load_checkpoint(result.refiner)
    assert trainer.fit_gate_on_pairs(model, train, None, 0)["maps"] == 2 * 6 < 6 * len(train.patches)

    cfg = _config(tmp_path, {"trust": True}, {"steps": 3, "spread_steps": 0})
    files = train_refiner(load_train_config(cfg, []), tmp_path / "files", progress=False)
    assert not bool(load_checkpoint(files.refiner).scene_gate.fitted)
    assert not bool(load_checkpoint(files.refiner).end_stage.fitted)
    assert bool(load_checkpoint(files.refiner).spread_calibrator.fitted)  # on the mapper's own maps
    report = json.loads((tmp_path / "files" / "train_report.json").read_text())["scene_gate"]
    assert report == {"fitted": False, "why": report["why"]} and "paired files" in report["why"]


def test_bucketed_batches_cover_the_epoch_and_deal_one_process_batches_out_to_the_ranks():
    from mapdiffusion.training.trainer import _Dist, _global_batch, _rank_batches, _steps_per_epoch

    n, batch = 96, 4
    sizes = np.random.default_rng(3).integers(1, 60, n)
    one = _rank_batches(n, _Dist(), 7, 2, 2 * batch, sizes)
    two = _rank_batches(n, _Dist(rank=0, world=2), 7, 2, batch, sizes)
    assert len(one[0]) == len(two[0]) == _steps_per_epoch(n, _Dist(rank=0, world=2), batch)
    for k in range(len(one[0])):
        assert np.array_equal(_global_batch(two, k), one[0][k])
    assert sorted(np.concatenate(one[0]).tolist()) == list(range(n))
    # each batch holds maps of similar size, far more alike than an unbucketed epoch's batches
    spread = lambda batches: np.mean([np.ptp(sizes[b]) for b in batches])  # noqa: E731
    assert spread(one[0]) < 0.3 * spread(_rank_batches(n, _Dist(), 7, 2, 2 * batch)[0])
    assert not np.array_equal(
        np.concatenate(one[0]), np.concatenate(_rank_batches(n, _Dist(), 7, 3, 8, sizes)[0])
    )
