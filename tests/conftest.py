"""Shared fixtures: the real-data folder (skipped with a reason when absent) and Hypothesis profiles."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    max_examples=40,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", deadline=None, max_examples=25)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))

# Test tensors are tiny: one thread is faster than two fighting over two cores with other work.
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``$MAPDIFFUSION_DATA`` if set, else ``../shared/data`` beside the repository."""
    return Path(os.environ.get("MAPDIFFUSION_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = shared_data_dir()
    if not (path / "README.md").exists():
        pytest.skip(f"real data folder not found at {path} (set MAPDIFFUSION_DATA or place ../shared/data)")
    return path
