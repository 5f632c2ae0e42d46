"""Reference models: QCNet-compatible map encoder, VectorNet and the predictors built on them.

Names load lazily (``torch_geometric`` is only imported when a model is first used).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "AttentionLayer": "mapdiffusion.models.attention_layer",
    "FourierEmbedding": "mapdiffusion.models.fourier_embedding",
    "QCNetMapEncoder": "mapdiffusion.models.qcnet_map_encoder",
    "map_to_heterodata": "mapdiffusion.models.map_heterodata",
    "ElementEncoding": "mapdiffusion.models.map_heterodata",
    "install_torch_cluster_shim": "mapdiffusion.models.torch_cluster_shim",
    "uninstall_torch_cluster_shim": "mapdiffusion.models.torch_cluster_shim",
    "weight_init": "mapdiffusion.models.weight_init",
    # QCNet's map graph: fields, vocabularies, angles and the relative descriptor, defined once
    "relative_descriptors": "mapdiffusion.models.qcnet_fields",
    "segment_orientation": "mapdiffusion.models.qcnet_fields",
    "segment_magnitude": "mapdiffusion.models.qcnet_fields",
    "point_successors": "mapdiffusion.models.qcnet_fields",
    "polygon_anchors": "mapdiffusion.models.qcnet_fields",
    "wrap_angle": "mapdiffusion.models.qcnet_fields",
    "angle_between_2d_vectors": "mapdiffusion.models.qcnet_fields",
    "DatasetVocabulary": "mapdiffusion.models.qcnet_fields",
    "dataset_vocabulary": "mapdiffusion.models.qcnet_fields",
    "ElementType": "mapdiffusion.models.qcnet_fields",
    "PointSide": "mapdiffusion.models.qcnet_fields",
    "PointType": "mapdiffusion.models.qcnet_fields",
    "PolygonIsIntersection": "mapdiffusion.models.qcnet_fields",
    "PolygonToPolygonType": "mapdiffusion.models.qcnet_fields",
    "PolygonType": "mapdiffusion.models.qcnet_fields",
    "VectorNet": "mapdiffusion.models.vectornet",
    "SubgraphLayer": "mapdiffusion.models.vectornet",
    "PolylineSubgraph": "mapdiffusion.models.vectornet",
    "GlobalGraph": "mapdiffusion.models.vectornet",
    "normalise_vectors": "mapdiffusion.models.vectornet",
    "VectorNetPredictor": "mapdiffusion.models.vectornet_predictor",
    "VectorNetPredictorConfig": "mapdiffusion.models.vectornet_predictor",
    "TrajectoryPrediction": "mapdiffusion.models.vectornet_predictor",
    "TrajectoryLoss": "mapdiffusion.models.vectornet_predictor",
    "trajectory_loss": "mapdiffusion.models.vectornet_predictor",
    "VectorLayout": "mapdiffusion.models.vectornet_layout",
    "vector_layout": "mapdiffusion.models.vectornet_layout",
    "group_slots": "mapdiffusion.models.vectornet_layout",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'mapdiffusion.models' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return __all__
