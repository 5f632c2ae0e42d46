"""Fuzzing the readers of tree-shaped files: Argoverse 2 map JSON, WOMD JSON (plain and gzip),
CommonRoad XML, ScenarioNet pickles and MapTR / StreamMapNet prediction dicts.

Each case takes a small valid input from ``conftest.py`` and breaks it: its bytes truncated or
overwritten, one node dropped, retyped (str, number, bool, null, list, object) or set to NaN/inf,
or the scene emptied. Reading it must give a valid object whose coordinates are finite where
valid, or raise :class:`DataFormatError` whose message names the file and a field; any other
exception fails the case. The cases tried per reader are written at the end of the module.
"""

from __future__ import annotations

import copy
import gzip
import json
import math
import pickle
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Callable
from functools import reduce
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapdiffusion.data import ElementArrays, Scene, from_layout
from mapdiffusion.data.av2 import read_av2_map
from mapdiffusion.data.commonroad import read_commonroad
from mapdiffusion.data.nuscenes import read_scenarionet
from mapdiffusion.data.schema import MapData
from mapdiffusion.data.womd import read_womd

from .fuzzing import Tally

EXAMPLES = 100
"""Hypothesis examples per test; each reader has two tests (bytes and structure; lists and arrays)."""
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TALLY = Tally()
"""(reader, "parsed" or "refused") -> cases, for the summary."""

RETYPED = ("x", 1, 2.5, True, None, [], {})
NONFINITE = (math.nan, math.inf, -math.inf)


# ---------------------------------------------------------------- the check


def _finite(values: np.ndarray, where: np.ndarray | None = None) -> bool:
    values = np.asarray(values, dtype=np.float64)
    return bool(np.isfinite(values if where is None else values[where]).all())


def assert_valid(result: object) -> None:
    """Everything the reader returned is finite where valid (sizes may be NaN, never inf)."""
    if isinstance(result, Scene):
        assert_valid(result.map)
        t = result.tracks
        assert _finite(t.timestamps) and not np.isinf(t.size).any()
        assert all(_finite(a, t.valid) for a in (t.position, t.velocity, t.heading))
        if result.traffic_lights is not None:
            assert _finite(result.traffic_lights.stop_point)
    elif isinstance(result, MapData):
        assert all(_finite(e) for e in (*result.elements, *result.drivable_areas))
    elif isinstance(result, ElementArrays):
        assert _finite(result.points) and _finite(result.scores)
    else:
        raise AssertionError(f"unexpected result {type(result).__name__}")


def expect_clean(reader: str, read: Callable[[], object], path: Path) -> None:
    TALLY.expect_clean(reader, read, path, assert_valid)


@pytest.fixture(scope="module", autouse=True)
def _summary(request):
    yield
    TALLY.report(request, Path(__file__).name)


# ---------------------------------------------------------------- breaking inputs


def _index(n: int) -> st.SearchStrategy[int]:
    """An index below ``n``, with the first (shallowest) 40 drawn more often."""
    return st.integers(0, n - 1) | st.integers(0, min(n, 40) - 1)


@st.composite
def broken_bytes(draw, raw: bytes) -> bytes:
    """``raw`` truncated at a random byte, or with 1-8 random bytes overwritten."""
    if draw(st.booleans()):
        return raw[: draw(st.integers(0, len(raw) - 1))]
    out = bytearray(raw)
    for _ in range(draw(st.integers(1, 8))):
        out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
    return bytes(out)


def _children(node: object) -> list:
    if isinstance(node, dict):
        return list(node)
    return list(range(len(node))) if isinstance(node, list) else []


def _at(tree: object, path: tuple) -> object:
    return reduce(lambda node, key: node[key], path, tree)


def _numeric(node: object) -> bool:
    if isinstance(node, np.ndarray):
        return node.size > 0 and node.dtype.kind in "fiu"
    return type(node) in (int, float) or isinstance(node, np.floating)


@st.composite
def edited_tree(draw, tree: object) -> object:
    """A deep copy of a dict/list tree with one node dropped, retyped or set to NaN/inf."""
    tree = copy.deepcopy(tree)
    paths, queue = [], deque([()])
    while queue:  # breadth first, so that small indices are shallow nodes
        path = queue.popleft()
        paths.append(path)
        queue.extend((*path, key) for key in _children(_at(tree, path)))
    op = draw(st.sampled_from(["drop", "retype", "nonfinite"]))
    if op == "drop":
        paths = paths[1:]
    elif op == "nonfinite":
        paths = [p for p in paths if _numeric(_at(tree, p))]
    path = paths[draw(_index(len(paths)))]
    if op == "drop":
        del _at(tree, path[:-1])[path[-1]]
        return tree
    if op == "retype":
        value = copy.deepcopy(draw(st.sampled_from(RETYPED)))
    else:
        value = draw(st.sampled_from(NONFINITE))
        node = _at(tree, path)
        if isinstance(node, np.ndarray):
            node = node.astype(np.float64)  # a copy
            node.flat[draw(_index(node.size))] = value
            value = node
    if not path:
        return value
    _at(tree, path[:-1])[path[-1]] = value
    return tree


@st.composite
def edited_xml(draw, text: str) -> bytes:
    """The XML with one element dropped, its text replaced or made NaN/inf, or an attribute changed."""
    root = ET.fromstring(text)
    nodes = list(root.iter())
    op = draw(st.sampled_from(["drop", "text", "nonfinite", "attribute"]))
    if op == "drop":
        parents = {child: parent for parent in nodes for child in parent}
        node = nodes[1:][draw(_index(len(nodes) - 1))]
        parents[node].remove(node)
    elif op == "text":
        nodes[draw(_index(len(nodes)))].text = draw(st.sampled_from(["x", "", "-3", "2.5", None]))
    elif op == "nonfinite":
        numeric = [n for n in nodes if n.text and n.text.strip().lstrip("-").replace(".", "", 1).isdigit()]
        numeric[draw(_index(len(numeric)))].text = draw(st.sampled_from(["nan", "inf", "-inf", "1e400"]))
    else:
        owners = [n for n in nodes if n.attrib]
        node = owners[draw(_index(len(owners)))]
        key = draw(st.sampled_from(sorted(node.attrib)))
        value = draw(st.sampled_from([None, "x", "", "nan", "-1", "0"]))
        if value is None:
            del node.attrib[key]
        else:
            node.set(key, value)
    return ET.tostring(root)


# ---------------------------------------------------------------- valid inputs


def _lists(tree: object) -> object:
    """Tuples as lists, so that every container of the tree can be edited in place."""
    if isinstance(tree, dict):
        return {k: _lists(v) for k, v in tree.items()}
    return [_lists(v) for v in tree] if isinstance(tree, list | tuple) else tree


class Inputs(dict):
    """The valid inputs by name; a short repr keeps Hypothesis' failure reports readable."""

    def __repr__(self) -> str:
        return f"Inputs({sorted(self)})"


@pytest.fixture(scope="module")
def valid(tmp_path_factory, synth):
    """The valid inputs every case starts from, and a folder to write broken copies into."""
    work = tmp_path_factory.mktemp("fuzz")
    av2_map = json.loads(synth.write_av2_map(work / "valid_av2.json").read_text())
    commonroad = synth.write_commonroad(work / "valid_cr.xml").read_text()
    womd = synth.womd_dict("new")
    womd["objects"] = womd["objects"][:3]  # ego, oncoming, crossing: enough to tell the unit
    womd["metadata"]["tracks_to_predict"] = womd["metadata"]["tracks_to_predict"][:1]
    nuscenes = _lists(synth.scenarionet_dict(num_steps=6))
    rng = np.random.default_rng(0)
    prediction = {
        "vectors": rng.normal(size=(3, 4, 2)).round(3).tolist(),
        "labels": [0, 1, 2],
        "scores": [0.9, 0.5, 0.25],
    }
    return Inputs(
        work=work, av2=av2_map, commonroad=commonroad, womd=womd, nuscenes=nuscenes, prediction=prediction
    )


def _array(value: object) -> object:
    try:
        return np.asarray(value) if isinstance(value, list) else value
    except ValueError:  # ragged
        return value


def _av2(valid, raw: bytes) -> None:
    path = valid["work"] / "log_map_archive_x____PIT_city_1.json"
    path.write_bytes(raw)
    expect_clean("read_av2_map", lambda: read_av2_map(path), path)


def _womd(valid, raw: bytes, gz: bool) -> None:
    path = valid["work"] / ("scene.json.gz" if gz else "scene.json")
    path.write_bytes(raw)
    expect_clean("read_womd", lambda: read_womd(path), path)


def _commonroad(valid, raw: bytes) -> None:
    path = valid["work"] / "SYN-1_1_T-1.xml"
    path.write_bytes(raw)
    expect_clean("read_commonroad", lambda: read_commonroad(path), path)


def _nuscenes(valid, raw: bytes) -> None:
    path = valid["work"] / "sd_nuscenes_v1.0-mini_scene-9999.pkl"
    path.write_bytes(raw)
    expect_clean("read_scenarionet", lambda: read_scenarionet(path), path)


def _layout(prediction: object, layout: str) -> None:
    expect_clean("from_layout", lambda: from_layout(prediction, layout, source="pred"), Path("pred"))


# ---------------------------------------------------------------- Argoverse 2 map


@FUZZ
@given(data=st.data())
def test_av2_map_broken_bytes(valid, data):
    _av2(valid, data.draw(broken_bytes(json.dumps(valid["av2"]).encode())))


@FUZZ
@given(data=st.data())
def test_av2_map_edited(valid, data):
    _av2(valid, json.dumps(data.draw(edited_tree(valid["av2"]))).encode())


def test_av2_map_empty(valid):
    _av2(valid, b'{"lane_segments": {}, "drivable_areas": {}, "pedestrian_crossings": {}}')


# ---------------------------------------------------------------- WOMD


@FUZZ
@given(data=st.data(), gz=st.booleans())
def test_womd_broken_bytes(valid, data, gz):
    raw = json.dumps(valid["womd"]).encode()
    _womd(valid, data.draw(broken_bytes(gzip.compress(raw, mtime=0) if gz else raw)), gz)


@FUZZ
@given(data=st.data())
def test_womd_edited(valid, data):
    _womd(valid, json.dumps(data.draw(edited_tree(valid["womd"]))).encode(), gz=False)


@pytest.mark.parametrize("key", ["roads", "objects", "tl_states"])
def test_womd_empty(valid, key):
    _womd(valid, json.dumps({**valid["womd"], key: {} if key == "tl_states" else []}).encode(), gz=False)


# ---------------------------------------------------------------- CommonRoad


@FUZZ
@given(data=st.data())
def test_commonroad_broken_bytes(valid, data):
    _commonroad(valid, data.draw(broken_bytes(valid["commonroad"].encode())))


@FUZZ
@given(data=st.data())
def test_commonroad_edited(valid, data):
    _commonroad(valid, data.draw(edited_xml(valid["commonroad"])))


def test_commonroad_empty(valid):
    _commonroad(valid, b'<commonRoad timeStepSize="0.1" benchmarkID="EMPTY-1"></commonRoad>')


# ---------------------------------------------------------------- ScenarioNet


@FUZZ
@given(data=st.data())
def test_scenarionet_broken_bytes(valid, data):
    _nuscenes(valid, data.draw(broken_bytes(pickle.dumps(valid["nuscenes"], protocol=4))))


@FUZZ
@given(data=st.data())
def test_scenarionet_edited(valid, data):
    _nuscenes(valid, pickle.dumps(data.draw(edited_tree(valid["nuscenes"])), protocol=4))


@pytest.mark.parametrize("key", ["map_features", "tracks"])
def test_scenarionet_empty(valid, key):
    _nuscenes(valid, pickle.dumps({**valid["nuscenes"], key: {}}, protocol=4))


# dtype("m8", False, True) given a float64's state: numpy's own dtype.__setstate__ segfaults on it
TIMEDELTA_WITH_FLOAT_STATE = (
    b"\x80\x02cnumpy\ndtype\nX\x02\x00\x00\x00m8\x89\x88\x87R"
    b"(K\x03X\x01\x00\x00\x00<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb."
)


def test_scenarionet_malformed_dtype_state_is_refused_not_a_crash(valid):
    path = valid["work"] / "sd_malformed_dtype.pkl"
    path.write_bytes(TIMEDELTA_WITH_FLOAT_STATE)
    code = f"from mapdiffusion.data.nuscenes import read_scenarionet\nread_scenarionet({str(path)!r})"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 1, (run.returncode, run.stderr[-500:])  # a segfault is -11
    assert "UnreadablePickleError" in run.stderr and "'m8'" in run.stderr, run.stderr[-500:]


# ---------------------------------------------------------------- MapTR / StreamMapNet predictions


@FUZZ
@given(data=st.data(), layout=st.sampled_from(["maptr", "streammapnet"]))
def test_layout_edited_lists(valid, data, layout):
    _layout(data.draw(edited_tree(valid["prediction"])), layout)


@FUZZ
@given(data=st.data(), layout=st.sampled_from(["maptr", "streammapnet"]))
def test_layout_edited_arrays(valid, data, layout):
    prediction = data.draw(edited_tree(valid["prediction"]))
    if isinstance(prediction, dict):  # numpy arrays where a value is still a regular list
        prediction = {k: _array(v) for k, v in prediction.items()}
    _layout(prediction, layout)


def test_layout_empty():
    _layout({"vectors": np.zeros((0, 20, 2)), "labels": np.zeros(0, np.int64)}, "maptr")
