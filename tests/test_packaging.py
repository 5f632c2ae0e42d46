"""The wheel ships `adapters/` as `mapdiffusion.adapters`, and `import mapdiffusion` stays cheap."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel_files(tmp_path_factory) -> list[str]:
    out = tmp_path_factory.mktemp("wheel")
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        str(REPO),
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(out),
    ]
    subprocess.run(cmd, check=True, capture_output=True, cwd=out)
    (wheel,) = out.glob("mapdiffusion-*.whl")
    return zipfile.ZipFile(wheel).namelist()


def test_wheel_ships_adapters_inside_mapdiffusion(wheel_files):
    assert "mapdiffusion/adapters/__init__.py" in wheel_files
    assert not [f for f in wheel_files if f.startswith("adapters/")], (
        "wheel must not install a top-level `adapters`"
    )
    assert "mapdiffusion/py.typed" in wheel_files
    tops = {f.split("/")[0] for f in wheel_files}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"mapdiffusion"}


def test_wheel_holds_every_source_module(wheel_files):
    expected = {
        f"mapdiffusion/{p.relative_to(REPO / 'mapdiffusion').as_posix()}"
        for p in (REPO / "mapdiffusion").rglob("*.py")
    }
    expected |= {
        f"mapdiffusion/adapters/{p.relative_to(REPO / 'adapters').as_posix()}"
        for p in (REPO / "adapters").rglob("*.py")
    }
    missing = sorted(expected - set(wheel_files))
    assert not missing, f"modules missing from the wheel (add their package to pyproject.toml): {missing}"


def test_console_script_is_declared(wheel_files):
    import zipfile as _  # noqa: F401

    entry = [f for f in wheel_files if f.endswith("entry_points.txt")]
    assert entry


def test_import_is_cheap():
    code = (
        "import sys, mapdiffusion, mapdiffusion.adapters;"
        "heavy = [m for m in ('torch_geometric', 'scipy', 'pyarrow', 'matplotlib', 'safetensors') if m in sys.modules];"
        "print(','.join(heavy))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True
    ).stdout.strip()
    assert out == "", f"`import mapdiffusion` pulled in optional or heavy modules: {out}"
