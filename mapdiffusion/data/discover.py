"""Find and load every scene under a data root laid out like ``shared/data``.

Layout (folders may hold any number of logs; sub-folders such as split names are searched too)::

    <root>/av2/sensor/<log id>/{annotations[_with_ego].feather, city_SE3_egovehicle.feather,
                               map/log_map_archive_*.json}
    <root>/av2/forecasting/<scenario id>/{scenario_*.parquet, log_map_archive_*.json}
    <root>/nuscenes*/sd_*.pkl             (ScenarioNet scenarios)
    <root>/commonroad*/*.xml
    <root>/womd*/*.json.gz, *.json        (Waymo Open Motion, GPUDrive / Nocturne JSON)

Names are stable and short: ``av2-sensor:7fab2350`` and ``av2-forecasting:0a1e6f0a`` (the first
8 characters of the id, or the whole id where two ids share them), ``nuscenes:0061``,
``commonroad:USA_US101-3_3_T-1`` and ``womd:tfrecord-00000-of-00150_238786b3cccc4a0e`` (the file
name without ``.json.gz`` / ``.json``).
"""

from __future__ import annotations

import enum
import logging
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mapdiffusion.data.schema import Scene

logger = logging.getLogger(__name__)


class SourceKind(str, enum.Enum):
    """Where a scene comes from; the value is the prefix of its name."""

    AV2_SENSOR = "av2-sensor"
    AV2_FORECASTING = "av2-forecasting"
    NUSCENES = "nuscenes"
    COMMONROAD = "commonroad"
    WOMD = "womd"


@dataclass(frozen=True)
class SceneRef:
    """A scene found on disk, not yet loaded.

    Args:
        name: the stable scene name.
        kind: the source format.
        path: the log/scenario folder (av2) or the file (nuScenes, CommonRoad, WOMD).
        files: every file the reader opens, for cache keys.
    """

    name: str
    kind: SourceKind
    path: Path
    files: tuple[Path, ...]

    @property
    def full_id(self) -> str:
        """``<kind>:<full folder or file name>``, e.g. ``av2-sensor:7fab2350-7eaf-...``."""
        if self.kind == SourceKind.WOMD:
            from mapdiffusion.data.womd import scene_name

            return scene_name(self.path)
        return f"{self.kind.value}:{self.path.name if self.path.is_dir() else self.path.stem}"

    def load(self) -> Scene:
        """Read the scene (tabular av2 files need the ``data`` extra)."""
        if self.kind == SourceKind.AV2_SENSOR:
            from mapdiffusion.data.av2 import read_av2_sensor_log

            return read_av2_sensor_log(self.path, name=self.name)
        if self.kind == SourceKind.AV2_FORECASTING:
            from mapdiffusion.data.av2 import read_av2_forecasting_scenario

            return read_av2_forecasting_scenario(self.path, name=self.name)
        if self.kind == SourceKind.NUSCENES:
            from mapdiffusion.data.nuscenes import read_scenarionet

            return read_scenarionet(self.path, name=self.name)
        if self.kind == SourceKind.WOMD:
            from mapdiffusion.data.womd import read_womd

            return read_womd(self.path, name=self.name)
        from mapdiffusion.data.commonroad import read_commonroad

        return read_commonroad(self.path, name=self.name)


def _find(folder: Path, pattern: str) -> list[Path]:
    """Files matching ``pattern`` under ``folder``, following symlinked folders (once each)."""
    found, seen = [], set()
    for dirpath, dirnames, _ in os.walk(folder, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen:
            dirnames[:] = []
            continue
        seen.add(real)
        found += [p for p in Path(dirpath).glob(pattern) if p.is_file()]
    return sorted(found)


def _short_names(kind: SourceKind, folders: list[Path]) -> list[str]:
    counts = Counter(f.name[:8] for f in folders)
    return [f"{kind.value}:{f.name[:8] if counts[f.name[:8]] == 1 else f.name}" for f in folders]


def _av2_sensor(root: Path) -> list[SceneRef]:
    refs = []
    for pose in _find(root / "av2" / "sensor", "city_SE3_egovehicle.feather"):
        log = pose.parent
        ann = [log / n for n in ("annotations.feather", "annotations_with_ego.feather") if (log / n).exists()]
        maps = sorted((log / "map").glob("log_map_archive_*.json"))
        if not ann or len(maps) != 1:
            logger.warning("skipping %s: needs annotations and one map/log_map_archive_*.json", log)
            continue
        refs.append((log, (ann[0], pose, maps[0])))
    names = _short_names(SourceKind.AV2_SENSOR, [log for log, _ in refs])
    return [
        SceneRef(n, SourceKind.AV2_SENSOR, log, files) for n, (log, files) in zip(names, refs, strict=True)
    ]


def _av2_forecasting(root: Path) -> list[SceneRef]:
    refs = []
    for parquet in _find(root / "av2" / "forecasting", "scenario_*.parquet"):
        folder = parquet.parent
        maps = sorted(folder.glob("log_map_archive_*.json"))
        if len(maps) != 1:
            logger.warning("skipping %s: needs one log_map_archive_*.json", folder)
            continue
        refs.append((folder, (parquet, maps[0])))
    names = _short_names(SourceKind.AV2_FORECASTING, [f for f, _ in refs])
    return [
        SceneRef(n, SourceKind.AV2_FORECASTING, f, files) for n, (f, files) in zip(names, refs, strict=True)
    ]


def discover_scenes(root: str | Path) -> list[SceneRef]:
    """Every scene under ``root`` (see the module docstring), sorted by name.

    Raises:
        FileNotFoundError: ``root`` is not a folder.
        ValueError: two scenes get the same name.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"data root {root} is not a folder")
    from mapdiffusion.data import womd
    from mapdiffusion.data.nuscenes import scene_name

    refs = _av2_sensor(root) + _av2_forecasting(root)
    for folder in sorted(root.glob("nuscenes*")):
        refs += [SceneRef(scene_name(p), SourceKind.NUSCENES, p, (p,)) for p in _find(folder, "sd_*.pkl")]
    for folder in sorted(root.glob("commonroad*")):
        refs += [
            SceneRef(f"commonroad:{p.stem}", SourceKind.COMMONROAD, p, (p,)) for p in _find(folder, "*.xml")
        ]
    for folder in sorted(root.glob("womd*")):
        files = sorted(_find(folder, "*.json.gz") + _find(folder, "*.json"))
        refs += [SceneRef(womd.scene_name(p), SourceKind.WOMD, p, (p,)) for p in files]
    repeated = [n for n, c in Counter(r.name for r in refs).items() if c > 1]
    if repeated:
        raise ValueError(f"scene names are not unique under {root}: {repeated}")
    return sorted(refs, key=lambda r: r.name)


def find_scene(refs: Sequence[SceneRef], name: str) -> SceneRef:
    """The one scene whose name or :attr:`SceneRef.full_id` starts with ``name``.

    Raises:
        KeyError: no scene or several scenes match.
    """
    hits = [r for r in refs if r.name.startswith(name) or r.full_id.startswith(name)]
    if len(hits) != 1:
        raise KeyError(f"{len(hits)} scenes match {name!r}; known: {[r.name for r in refs]}")
    return hits[0]


def load_scenes(root: str | Path, names: Sequence[str] | None = None) -> list[Scene]:
    """Load the scenes under ``root``: all, or those matching ``names`` (see :func:`find_scene`)."""
    refs = discover_scenes(root)
    chosen = refs if names is None else [find_scene(refs, n) for n in names]
    return [r.load() for r in chosen]
