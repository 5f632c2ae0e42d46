"""Synthetic maps and small encoder settings shared by the model tests."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mapdiffusion.models.map_heterodata import map_to_heterodata
from mapdiffusion.models.qcnet_map_encoder import QCNetMapEncoder

SMALL = dict(
    hidden_dim=16,
    num_historical_steps=3,
    pl2pl_radius=12.0,
    num_freq_bands=4,
    num_layers=2,
    num_heads=2,
    head_dim=8,
    dropout=0.0,
)


def synthetic_scene(num_elements: int, seed: int = 0, dim: int = 2, dataset: str = "argoverse_v2"):
    """A random map: wiggly polylines of 2..6 vertices within ~30 m, chained as successors."""
    rng = np.random.default_rng(seed)
    polylines = []
    for _ in range(num_elements):
        k = int(rng.integers(2, 7))
        start = rng.uniform(-15, 15, size=dim)
        steps = rng.normal(scale=2.0, size=(k - 1, dim)) + np.r_[2.0, 0.0, 0.0][:dim]
        polylines.append(np.vstack([start, start + np.cumsum(steps, axis=0)]))
    classes = [int(c) for c in rng.integers(0, 4, size=num_elements)]
    successors = [(i, i + 1) for i in range(0, num_elements - 1, 2)]
    return map_to_heterodata(
        polylines,
        classes,
        dataset=dataset,
        successors=successors,
        left_neighbors=[(1, 0)] if num_elements > 1 else None,
    )


def make_encoder(dataset: str = "argoverse_v2", input_dim: int = 2, **overrides):
    return QCNetMapEncoder(dataset=dataset, input_dim=input_dim, **{**SMALL, **overrides})


@pytest.fixture(autouse=True)
def single_thread():
    """These models are tiny: intra-op threads only add contention on a shared machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def scene():
    return synthetic_scene


@pytest.fixture
def encoder():
    return make_encoder
