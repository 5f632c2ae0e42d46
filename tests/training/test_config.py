"""The train-refiner config: defaults build, every bad field is named, overrides apply."""

from __future__ import annotations

import json

import pytest

from mapdiffusion import MapDiffusion
from mapdiffusion.training import FIELD_DOCS, TrainConfig, load_train_config
from mapdiffusion.training.config import SECTIONS


def test_defaults_build_the_recommended_refiner(tmp_path):
    cfg = load_train_config(None, ['data.root="/some/folder"'])
    model = MapDiffusion(cfg.model.build())
    assert model.trust is not None and model.truncation.t_trunc == 11
    assert cfg.model.build().denoiser.neighbours == 8


def test_every_field_is_documented():
    fields = {f"{s}.{f}" for s, spec in SECTIONS.items() for f in spec.__dataclass_fields__}
    assert fields == set(FIELD_DOCS)


def test_file_and_overrides(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"data": {"root": "x"}, "schedule": {"steps": 50, "lr": 2e-3}}))
    cfg = load_train_config(path, ["schedule.steps=70", "model.core=unet1d"])
    assert cfg.schedule.steps == 70 and cfg.schedule.lr == 2e-3 and cfg.model.core == "unet1d"
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    "raw, named",
    [
        ({"data": {"root": "x"}, "optim": {}}, "unknown section"),
        ({"data": {"root": "x", "folder": "y"}}, "data.folder"),
        ({"data": {"root": "x"}, "schedule": {"steps": "many"}}, "schedule.steps"),
        ({"data": {"root": "x"}, "schedule": {"steps": 2.5}}, "schedule.steps"),
        ({"data": {"root": "x"}, "schedule": {"steps": 1}}, "schedule.steps"),
        ({"data": {"root": "x"}, "schedule": {"lr": float("nan")}}, "schedule.lr"),
        ({"data": {"root": "x"}, "schedule": {"flip": 1}}, "schedule.flip"),
        ({"data": {"root": "x"}, "model": {"core": "lstm"}}, "model.core"),
        ({"data": {"root": "x"}, "model": {"hidden_dim": 30, "num_heads": 4}}, "model.hidden_dim"),
        ({"data": {"root": "x"}, "model": {"t_trunc": None}}, "model.t_trunc"),
        ({"data": {"root": "x", "online": "y", "ground_truth": "z"}}, "data.root / data.online"),
        ({"data": {}}, "data.root / data.online"),
        ({"data": {"online": "y"}}, "data.ground_truth"),
        ({"data": {"root": "x", "val_fraction": 1.0}}, "data.val_fraction"),
        ({"data": {"root": "x", "layout": "vectormapnet"}}, "data.layout"),
        ({"data": "x"}, "section 'data'"),
    ],
)
def test_bad_fields_are_named(raw, named):
    with pytest.raises(ValueError, match=named.replace(".", r"\.").replace("(", r"\(")):
        TrainConfig.from_dict(raw, "cfg.json")


def test_unreadable_file_is_named(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="cfg.json"):
        load_train_config(path)
    with pytest.raises(ValueError, match="section.field=value"):
        load_train_config(None, ["steps=3"])
