"""Fuzzing the readers of tables and arrays: Argoverse 2 forecasting scenarios (parquet), sensor
logs (feather) and the patch cache (npz).

The contract is that of ``test_fuzz_readers.py``: each case breaks a small valid file (bytes
truncated or overwritten; a column or array dropped or retyped, a cell set to NaN/inf or null,
an integer nudged; the rows emptied) and reading it gives a valid object, finite where valid, or
a :class:`DataFormatError` naming the file and a field. The check is repeated here rather than
shared because test modules cannot import one another. Cases per reader are written at the end.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapdiffusion.data import DataFormatError, MapPatch, Scene
from mapdiffusion.data.av2 import read_av2_forecasting_scenario, read_av2_sensor_log
from mapdiffusion.data.cache import load_patches, save_patches

from .fuzzing import Tally

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
feather = pytest.importorskip("pyarrow.feather")

EXAMPLES = 100
"""Hypothesis examples per test; each reader has a bytes test and a structure test."""
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TALLY = Tally()
"""(reader, "parsed" or "refused") -> cases, for the summary."""
NONFINITE = (math.nan, math.inf, -math.inf)


# ---------------------------------------------------------------- the check


def _finite(values: np.ndarray, where: np.ndarray | None = None) -> bool:
    values = np.asarray(values, dtype=np.float64)
    return bool(np.isfinite(values if where is None else values[where]).all())


def assert_valid(result: object) -> None:
    """Everything the reader returned is finite where valid (sizes may be NaN, never inf)."""
    if isinstance(result, Scene):
        assert all(_finite(e) for e in (*result.map.elements, *result.map.drivable_areas))
        t = result.tracks
        assert _finite(t.timestamps) and not np.isinf(t.size).any()
        assert all(_finite(a, t.valid) for a in (t.position, t.velocity, t.heading))
    elif isinstance(result, list):
        for patch in result:
            assert isinstance(patch, MapPatch)
            assert _finite(patch.points) and _finite(patch.origin) and math.isfinite(patch.heading)
    else:
        raise AssertionError(f"unexpected result {type(result).__name__}")


def expect_clean(reader: str, read: Callable[[], object], path: Path) -> None:
    TALLY.expect_clean(reader, read, path, assert_valid)


@pytest.fixture(scope="module", autouse=True)
def _summary(request):
    yield
    TALLY.report(request, Path(__file__).name)


# ---------------------------------------------------------------- breaking inputs


@st.composite
def broken_bytes(draw, raw: bytes) -> bytes:
    """``raw`` truncated at a random byte, or with 1-8 random bytes overwritten."""
    if draw(st.booleans()):
        return raw[: draw(st.integers(0, len(raw) - 1))]
    out = bytearray(raw)
    for _ in range(draw(st.integers(1, 8))):
        out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
    return bytes(out)


def _retyped(column: pa.ChunkedArray, kind: str) -> pa.Array:
    n = len(column)
    return {
        "string": lambda: pa.array([str(v) for v in column.to_pylist()]),
        "null": lambda: pa.nulls(n),
        "float": lambda: pa.array(np.linspace(-1.0, 1.0, n)),
        "int": lambda: pa.array(np.arange(n, dtype=np.int64)),
        "bool": lambda: pa.array(np.zeros(n, dtype=bool)),
        "list": lambda: pa.array([[1.0]] * n),
    }[kind]()


@st.composite
def edited_table(draw, table: pa.Table) -> pa.Table:
    """The table with one column dropped or retyped, or one cell made NaN/inf, null or nudged."""
    op = draw(st.sampled_from(["drop", "retype", "nonfinite", "null", "nudge"]))
    names = table.column_names
    if op == "nonfinite":
        names = [n for n in names if pa.types.is_floating(table.column(n).type)]
    elif op == "nudge":
        names = [n for n in names if pa.types.is_integer(table.column(n).type)]
    name = draw(st.sampled_from(names))
    i, column = table.column_names.index(name), table.column(name)
    if op == "drop":
        return table.remove_column(i)
    if op == "retype":
        kind = draw(st.sampled_from(["string", "null", "float", "int", "bool", "list"]))
        return table.set_column(i, name, _retyped(column, kind))
    values = column.to_pylist()
    row = draw(st.integers(0, len(values) - 1))
    if op == "null":
        values[row] = None
    elif op == "nonfinite":
        values[row] = draw(st.sampled_from(NONFINITE))
    else:
        values[row] += draw(st.sampled_from([-(10**9), -1, 1, 10**9]))
    return table.set_column(i, name, pa.array(values, type=column.type))


@st.composite
def edited_arrays(draw, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The arrays with one dropped, replaced by another dtype or shape, made NaN/inf or nudged."""
    arrays = dict(arrays)
    op = draw(st.sampled_from(["drop", "retype", "nonfinite", "nudge"]))
    kinds = {"nonfinite": "f", "nudge": "i"}.get(op, "fiubU")
    name = draw(st.sampled_from(sorted(k for k, v in arrays.items() if v.dtype.kind in kinds and v.size)))
    value = arrays[name]
    if op == "drop":
        del arrays[name]
    elif op == "retype":
        arrays[name] = draw(
            st.sampled_from(
                [
                    value.astype(str),
                    value.ravel(),
                    value.reshape(1, -1),
                    np.array(1.5),
                    np.zeros(0),
                    value.ravel()[:-1],
                ]
            )
        )
    else:
        value = value.copy()
        flat = draw(st.integers(0, value.size - 1))
        value.flat[flat] = draw(st.sampled_from(NONFINITE if op == "nonfinite" else [-(10**6), -1, 1, 10**6]))
        arrays[name] = value
    return arrays


# ---------------------------------------------------------------- valid inputs


class Inputs(dict):
    """The valid inputs by name; a short repr keeps Hypothesis' failure reports readable."""

    def __repr__(self) -> str:
        return f"Inputs({sorted(self)})"


@pytest.fixture(scope="module")
def valid(tmp_path_factory, synth):
    """Folders and files of the valid inputs; each case overwrites one file and restores it."""
    work = tmp_path_factory.mktemp("fuzz_tables")
    forecasting = synth.write_av2_forecasting(work / "22222222-synthetic")
    sensor = synth.write_av2_sensor_log(work / "11111111-synthetic")
    rng = np.random.default_rng(0)
    patches = [
        MapPatch(
            rng.normal(size=(n, 5, 2)),
            classes=np.arange(n) % 4,
            mask=np.ones(n, bool),
            origin=[1.0, -2.0 * n],
            heading=0.1 * n,
            scene=f"s{n}",
            time_index=n,
            track_index=0,
        )
        for n in (3, 2)
    ]
    save_patches(work / "valid.npz", patches)
    with np.load(work / "valid.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    return Inputs(
        work=work,
        forecasting=forecasting,
        sensor=sensor,
        parquet=next(forecasting.glob("scenario_*.parquet")),
        feathers=[sensor / "annotations.feather", sensor / "city_SE3_egovehicle.feather"],
        arrays=arrays,
    )


def _replaced(reader: str, read: Callable[[], object], folder: Path, path: Path, raw: bytes) -> None:
    """Read the folder with ``path`` holding ``raw``; the valid file is put back afterwards."""
    good = path.read_bytes()
    try:
        path.write_bytes(raw)
        expect_clean(reader, read, folder)
    finally:
        path.write_bytes(good)


def _table_bytes(table: pa.Table, parquet: bool) -> bytes:
    sink = io.BytesIO()
    (pq.write_table if parquet else feather.write_feather)(table, sink)
    return sink.getvalue()


def _forecasting(valid, raw: bytes) -> None:
    folder = valid["forecasting"]
    _replaced(
        "read_av2_forecasting_scenario",
        lambda: read_av2_forecasting_scenario(folder),
        folder,
        valid["parquet"],
        raw,
    )


def _sensor(valid, path: Path, raw: bytes) -> None:
    folder = valid["sensor"]
    _replaced("read_av2_sensor_log", lambda: read_av2_sensor_log(folder), folder, path, raw)


def _cache(valid, raw: bytes) -> None:
    path = valid["work"] / "patches.npz"
    path.write_bytes(raw)
    expect_clean("load_patches", lambda: load_patches(path), path)


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    sink = io.BytesIO()
    np.savez(sink, **arrays)
    return sink.getvalue()


# ---------------------------------------------------------------- Argoverse 2 forecasting


@FUZZ
@given(data=st.data())
def test_forecasting_broken_bytes(valid, data):
    _forecasting(valid, data.draw(broken_bytes(valid["parquet"].read_bytes())))


@FUZZ
@given(data=st.data())
def test_forecasting_edited(valid, data):
    table = pq.read_table(valid["parquet"])
    _forecasting(valid, _table_bytes(data.draw(edited_table(table)), parquet=True))


def test_forecasting_empty(valid):
    _forecasting(valid, _table_bytes(pq.read_table(valid["parquet"]).slice(0, 0), parquet=True))


# ---------------------------------------------------------------- Argoverse 2 sensor log


@FUZZ
@given(data=st.data(), which=st.sampled_from([0, 1]))
def test_sensor_log_broken_bytes(valid, data, which):
    path = valid["feathers"][which]
    _sensor(valid, path, data.draw(broken_bytes(path.read_bytes())))


@FUZZ
@given(data=st.data(), which=st.sampled_from([0, 1]))
def test_sensor_log_edited(valid, data, which):
    path = valid["feathers"][which]
    _sensor(valid, path, _table_bytes(data.draw(edited_table(feather.read_table(path))), parquet=False))


@pytest.mark.parametrize("which", [0, 1])
def test_sensor_log_empty(valid, which):
    path = valid["feathers"][which]
    _sensor(valid, path, _table_bytes(feather.read_table(path).slice(0, 0), parquet=False))


# ---------------------------------------------------------------- patch cache


@FUZZ
@given(data=st.data())
def test_cache_broken_bytes(valid, data):
    _cache(valid, data.draw(broken_bytes(_npz(valid["arrays"]))))


@FUZZ
@given(data=st.data())
def test_cache_edited(valid, data):
    _cache(valid, _npz(data.draw(edited_arrays(valid["arrays"]))))


def test_cache_empty(valid):
    save_patches(valid["work"] / "empty.npz", [])
    _cache(valid, (valid["work"] / "empty.npz").read_bytes())


def test_cache_whose_zip_claims_encryption(valid):
    """A flipped flag bit makes zipfile ask for a password (RuntimeError): refused, not raised."""
    raw = bytearray(_npz(valid["arrays"]))
    central = raw.find(b"PK\x01\x02")
    raw[central + 8] |= 1  # general purpose flag, bit 0: encrypted
    path = valid["work"] / "encrypted.npz"
    path.write_bytes(bytes(raw))
    with pytest.raises(DataFormatError, match="encrypted"):
        load_patches(path)
