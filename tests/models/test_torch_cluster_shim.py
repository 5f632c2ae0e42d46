"""Tests of the opt-in torch_cluster stand-in."""

from __future__ import annotations

import importlib.util
import sys
import types

import pytest
import torch

from mapdiffusion import graph
from mapdiffusion.models import torch_cluster_shim as shim_mod

HAS_REAL = importlib.util.find_spec("torch_cluster") is not None


@pytest.fixture
def clean_modules(monkeypatch):
    monkeypatch.delitem(sys.modules, "torch_cluster", raising=False)
    yield
    shim_mod.uninstall_torch_cluster_shim()


def test_nothing_is_registered_at_import(clean_modules):
    importlib.reload(shim_mod)
    import mapdiffusion.models  # noqa: F401

    assert "torch_cluster" not in sys.modules


@pytest.mark.skipif(HAS_REAL, reason="the real torch_cluster is installed")
def test_install_use_uninstall(clean_modules):
    shim = shim_mod.install_torch_cluster_shim()
    assert shim_mod.is_shim(shim) and sys.modules["torch_cluster"] is shim
    assert shim_mod.install_torch_cluster_shim() is shim  # idempotent
    namespace: dict = {}
    exec("from torch_cluster import radius, radius_graph", namespace)  # as upstream QCNet does
    assert namespace["radius_graph"] is graph.radius_graph and namespace["radius"] is graph.radius
    x = torch.tensor([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]])
    edges = namespace["radius_graph"](x=x, r=2.0, batch=None, loop=False, max_num_neighbors=300)
    assert edges.tolist() == [[1, 0], [0, 1]]
    assert shim_mod.uninstall_torch_cluster_shim() is True
    assert "torch_cluster" not in sys.modules
    assert shim_mod.uninstall_torch_cluster_shim() is False


def test_a_real_module_wins_unless_replaced(clean_modules, monkeypatch):
    real = types.ModuleType("torch_cluster")
    monkeypatch.setitem(sys.modules, "torch_cluster", real)
    assert shim_mod.install_torch_cluster_shim() is real
    assert shim_mod.uninstall_torch_cluster_shim() is False and sys.modules["torch_cluster"] is real
    replaced = shim_mod.install_torch_cluster_shim(replace=True)
    assert shim_mod.is_shim(replaced) and sys.modules["torch_cluster"] is replaced


@pytest.mark.parametrize("shim_first", [True, False], ids=["shim-then-pyg", "pyg-then-shim"])
def test_the_shim_works_before_and_after_torch_geometric_is_imported(shim_first):
    """In a fresh interpreter, in the documented order (shim, then QCNet's imports) and the other."""
    import subprocess
    import sys

    install = "from mapdiffusion.models import install_torch_cluster_shim; install_torch_cluster_shim()"
    pyg = "import torch_geometric, torch_geometric.typing"
    lines = [install, pyg] if shim_first else [pyg, install]
    code = "\n".join(
        [
            *lines,
            "import importlib.util, torch",
            "from torch_cluster import radius_graph",
            "assert importlib.util.find_spec('torch_cluster') is not None",
            "edges = radius_graph(torch.tensor([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]]), 2.0)",
            "assert edges.tolist() == [[1, 0], [0, 1]], edges",
        ]
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
