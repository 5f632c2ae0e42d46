"""Data: readers for real maps and tracks (Argoverse 2, nuScenes/ScenarioNet, CommonRoad, Waymo Open
Motion JSON) into one schema, and ego-centric map patches in the online-mapping convention.

Importing this package is cheap: pyarrow (for Argoverse 2 tables) is loaded on first use.
"""

from mapdiffusion.data.av2 import read_av2_forecasting_scenario, read_av2_map, read_av2_sensor_log
from mapdiffusion.data.av2_tracks import read_av2_forecasting_tracks, read_av2_sensor_tracks
from mapdiffusion.data.cache import cached_patches, load_patches, save_patches
from mapdiffusion.data.commonroad import read_commonroad
from mapdiffusion.data.discover import (
    SceneRef,
    SourceKind,
    discover_scenes,
    find_scene,
    load_scenes,
)
from mapdiffusion.data.errors import DataFormatError, MissingFieldError
from mapdiffusion.data.layouts import (
    CenterlinePolicy,
    ElementArrays,
    Layout,
    LayoutPrediction,
    from_layout,
    to_layout,
)
from mapdiffusion.data.nuscenes import RestrictedUnpickler, read_scenarionet, restricted_load
from mapdiffusion.data.patches import (
    MapPatch,
    PatchBatch,
    PatchConfig,
    extract_patch,
    extract_patches,
    stack_patches,
)
from mapdiffusion.data.sampling import Pose, PoseSampler, patches_at, sample_patches
from mapdiffusion.data.schema import (
    VEHICLE_TYPES,
    AgentType,
    ElementClass,
    MapData,
    Scene,
    SignalState,
    Tracks,
    TrafficLights,
)
from mapdiffusion.data.splits import BENCHMARK_SPLIT, Split, split_of, split_scenes, womd_split
from mapdiffusion.data.womd import WomdFormatError, heading_unit, read_womd

__all__ = [
    "AgentType",
    "BENCHMARK_SPLIT",
    "CenterlinePolicy",
    "DataFormatError",
    "ElementArrays",
    "ElementClass",
    "Layout",
    "LayoutPrediction",
    "MapData",
    "MapPatch",
    "MissingFieldError",
    "PatchBatch",
    "PatchConfig",
    "Pose",
    "PoseSampler",
    "RestrictedUnpickler",
    "Scene",
    "SceneRef",
    "SignalState",
    "SourceKind",
    "Split",
    "Tracks",
    "TrafficLights",
    "VEHICLE_TYPES",
    "WomdFormatError",
    "cached_patches",
    "discover_scenes",
    "extract_patch",
    "extract_patches",
    "find_scene",
    "from_layout",
    "heading_unit",
    "load_patches",
    "load_scenes",
    "patches_at",
    "read_av2_forecasting_scenario",
    "read_av2_forecasting_tracks",
    "read_av2_map",
    "read_av2_sensor_log",
    "read_av2_sensor_tracks",
    "read_commonroad",
    "read_scenarionet",
    "read_womd",
    "restricted_load",
    "sample_patches",
    "save_patches",
    "split_of",
    "split_scenes",
    "stack_patches",
    "to_layout",
    "womd_split",
]
