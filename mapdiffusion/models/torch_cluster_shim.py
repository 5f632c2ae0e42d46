"""Opt-in stand-in for ``torch_cluster``, so upstream QCNet imports without the compiled package.

Nothing happens at import: call :func:`install_torch_cluster_shim` before importing QCNet's
modules (``from torch_cluster import radius, radius_graph`` then resolves to
:mod:`mapdiffusion.graph`). Only ``radius`` and ``radius_graph`` are provided.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
from types import ModuleType

from mapdiffusion import graph

MODULE_NAME = "torch_cluster"
_MARKER = "__mapdiffusion_shim__"


def is_shim(module: ModuleType | None) -> bool:
    """Whether ``module`` is the stand-in made by :func:`install_torch_cluster_shim`."""
    return bool(getattr(module, _MARKER, False))


def install_torch_cluster_shim(replace: bool = False) -> ModuleType:
    """Register a ``torch_cluster`` module exposing mapdiffusion's ``radius`` and ``radius_graph``.

    Args:
        replace: install the stand-in even when the real ``torch_cluster`` is importable (or
            already imported); by default the real package wins and is returned unchanged.

    Returns:
        The module now found at ``sys.modules["torch_cluster"]``: the stand-in, or the real package.
    """
    current = sys.modules.get(MODULE_NAME)
    if current is not None and (is_shim(current) or not replace):
        return current
    if current is None and not replace and importlib.util.find_spec(MODULE_NAME) is not None:
        return importlib.import_module(MODULE_NAME)
    shim = ModuleType(MODULE_NAME, "mapdiffusion stand-in for torch_cluster (radius, radius_graph).")
    shim.radius = graph.radius  # type: ignore[attr-defined]
    shim.radius_graph = graph.radius_graph  # type: ignore[attr-defined]
    shim.__all__ = ["radius", "radius_graph"]  # type: ignore[attr-defined]
    setattr(shim, _MARKER, True)
    # a module in sys.modules without a spec makes importlib.util.find_spec raise ValueError, and
    # torch_geometric calls find_spec("torch_cluster") on import: give the stand-in one
    shim.__spec__ = importlib.machinery.ModuleSpec(MODULE_NAME, loader=None)
    sys.modules[MODULE_NAME] = shim
    return shim


def uninstall_torch_cluster_shim() -> bool:
    """Remove the stand-in from ``sys.modules`` (a real ``torch_cluster`` is never removed).

    Returns:
        Whether a stand-in was removed. Modules that already imported from it keep their names.
    """
    if is_shim(sys.modules.get(MODULE_NAME)):
        del sys.modules[MODULE_NAME]
        return True
    return False
