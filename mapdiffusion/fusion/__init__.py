"""The semantic raster BEV fusion stack of DiffSemanticFusion, as reference models.

Names load lazily: a rasteriser, MobileNet-v2 (torchvision's layout) and the raster encoder, a
heterogeneous scene graph and its HGT encoder, the graph → BEV scatter, the BEV fusion and the
truncated-diffusion planner.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "RasterConfig": "mapdiffusion.fusion.raster",
    "Rasteriser": "mapdiffusion.fusion.raster",
    "MobileNetV2": "mapdiffusion.fusion.mobilenet_v2",
    "RasterEncoder": "mapdiffusion.fusion.mobilenet_v2",
    "adapt_input_conv": "mapdiffusion.fusion.mobilenet_v2",
    "load_pretrained": "mapdiffusion.fusion.mobilenet_v2",
    "GraphConfig": "mapdiffusion.fusion.scene_graph",
    "SceneGraphEncoder": "mapdiffusion.fusion.scene_graph",
    "build_scene_graph": "mapdiffusion.fusion.scene_graph",
    "batch_graphs": "mapdiffusion.fusion.scene_graph",
    "scatter_to_bev": "mapdiffusion.fusion.scene_graph",
    "BEVFusion": "mapdiffusion.fusion.bev_fusion",
    "PlannerConfig": "mapdiffusion.fusion.planner",
    "PlanOutput": "mapdiffusion.fusion.planner",
    "TruncatedDiffusionPlanner": "mapdiffusion.fusion.planner",
    "kmeans_anchors": "mapdiffusion.fusion.planner",
    "FusionPlanner": "mapdiffusion.fusion.stack",
    "stack_inputs": "mapdiffusion.fusion.stack",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'mapdiffusion.fusion' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return __all__
