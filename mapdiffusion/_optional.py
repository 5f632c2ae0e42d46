"""Lazy imports of optional dependencies, with an ImportError that names the pip extra."""

from __future__ import annotations

import importlib
from types import ModuleType


def require(module: str, extra: str) -> ModuleType:
    """Import ``module`` or raise an ImportError telling the user which extra installs it.

    Args:
        module: dotted import name, e.g. ``"pyarrow.feather"``.
        extra: the pip extra of mapdiffusion that provides it, e.g. ``"data"``.

    Raises:
        ImportError: the module is not installed.
    """
    try:
        return importlib.import_module(module)
    except ImportError as error:
        top = module.split(".")[0]
        raise ImportError(
            f"{module!r} is needed for this feature but is not installed; "
            f"install it with `pip install 'mapdiffusion[{extra}]'` (or `pip install {top}`)."
        ) from error
