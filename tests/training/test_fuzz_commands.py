"""Fuzzing the two commands' inputs: a train-refiner config and a result file to refine (or to train
on). Every case either works, with finite output, or ends in an error naming the file and the field."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapdiffusion import MapDiffusion
from mapdiffusion.checkpoint import save_checkpoint
from mapdiffusion.data.errors import DataFormatError
from mapdiffusion.data.result_files import read_result_file
from mapdiffusion.refine_file import refine_result_file
from mapdiffusion.training import DataSpec, TrainConfig, load_train_config, pairs_from_files
from mapdiffusion.training.config import SECTIONS

from .conftest import write_pair

CASES = 60
"""Hypothesis examples per strategy below (the note reports the totals)."""
FUZZ = settings(
    max_examples=CASES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)

JSON_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.lists(st.integers(0, 3), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)
FIELDS = [(s, f) for s, spec in SECTIONS.items() for f in spec.__dataclass_fields__]


@FUZZ
@given(st.sampled_from(FIELDS), JSON_VALUES, st.sampled_from(["set", "delete", "unknown"]))
def test_fuzzed_config_works_or_names_the_field(field, value, how):
    raw = TrainConfig(data=DataSpec(root="data")).to_dict()
    section, name = field
    if how == "set":
        raw[section][name] = value
    elif how == "delete":
        del raw[section][name]
    else:
        raw[section]["zz_" + name] = value
    try:
        cfg = TrainConfig.from_dict(raw, "fuzz.json")
    except ValueError as e:
        text = str(e)
        assert text.startswith("fuzz.json: ")
        named = f"{section}.zz_{name}" if how == "unknown" else f"{section}.{name}"
        assert named in text or "data.root / data.online" in text or "data.ground_truth" in text
        return
    assert how != "unknown"
    assert cfg.to_dict()[section].get(name) is not None or value is None or how == "delete"
    MapDiffusion(cfg.model.build())  # a config that passes builds a model


@pytest.fixture(scope="module")
def fresh_refiner(tmp_path_factory):
    path = tmp_path_factory.mktemp("ck") / "fresh.safetensors"
    cfg = load_train_config(None, ['data.root="x"', "model.hidden_dim=16", "model.num_heads=2"])
    save_checkpoint(MapDiffusion(cfg.model.build()), path)
    return path


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pair")
    return write_pair(folder, 3), write_pair(folder, 3, "maptr")


def _mutate(node, path: list, rng_choice, value):
    """Replace (or drop) the node at ``path`` of a JSON tree."""
    *head, last = path
    parent = node
    for key in head:
        parent = parent[key]
    if rng_choice == "drop":
        if isinstance(parent, dict):
            del parent[last]
        else:
            parent.pop(last)
    else:
        parent[last] = value


def _paths(node, prefix=()):
    out = [list(prefix)] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, prefix + (i,))
    return out


def _check(tmp_path, path, fresh_refiner):
    """Refine and train-pair the file: success with finite output, or the named error."""
    try:
        read_result_file(path)
    except DataFormatError as e:
        assert str(path) in str(e) and e.field
        with pytest.raises(DataFormatError):
            refine_result_file(fresh_refiner, path, tmp_path / "out.json", progress=False)
        return
    out = tmp_path / "out.json"
    refine_result_file(fresh_refiner, path, out, progress=False)
    for sample in read_result_file(out).samples.values():
        assert all(np.isfinite(p).all() for p in sample.points)
    try:
        pairs = pairs_from_files(DataSpec(online=str(path), ground_truth=str(path)))
        assert np.isfinite(pairs.online).all() and np.isfinite(pairs.gt).all()
    except ValueError as e:  # nothing matched, or no element: a named, plain-words error
        assert str(path) in str(e)


@FUZZ
@given(data=st.data(), which=st.sampled_from([0, 1]), how=st.sampled_from(["drop", "set"]), value=JSON_VALUES)
def test_fuzzed_result_file_structure(tmp_path, fresh_refiner, pair, data, which, how, value):
    source = pair[which][0]
    raw = json.loads(source.read_text())
    paths = _paths(raw)
    target = data.draw(st.sampled_from(paths))
    _mutate(raw, target, how, value)
    path = tmp_path / f"mutated_{which}.json"
    path.write_text(json.dumps(raw, allow_nan=True))
    _check(tmp_path, path, fresh_refiner)


@FUZZ
@given(data=st.data(), which=st.sampled_from([0, 1]), how=st.sampled_from(["truncate", "overwrite"]))
def test_fuzzed_result_file_bytes(tmp_path, fresh_refiner, pair, data, which, how):
    blob = bytearray(pair[which][0].read_bytes())
    at = data.draw(st.integers(0, len(blob) - 1))
    if how == "truncate":
        blob = blob[:at]
    else:
        chunk = data.draw(st.binary(min_size=1, max_size=4))
        blob[at : at + len(chunk)] = chunk
    path = tmp_path / f"bytes_{which}.json"
    path.write_bytes(bytes(blob))
    _check(tmp_path, path, fresh_refiner)


def test_nan_in_a_point_is_named(tmp_path, pair):
    raw = json.loads(pair[0][0].read_text())
    token = next(iter(raw["results"]))
    raw["results"][token]["vectors"][0][3][1] = math.nan
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(DataFormatError, match=rf"results\.{token}\.vectors\[0\].*NaN"):
        read_result_file(path)
