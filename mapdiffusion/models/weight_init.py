"""QCNet's parameter initialisation for the layer kinds the reference models use."""

from __future__ import annotations

from torch import nn


def weight_init(module: nn.Module) -> None:
    """Initialise one module in place, as QCNet does; meant for ``model.apply(weight_init)``.

    ``Linear``: Xavier-uniform weight, zero bias. ``Embedding``: normal with std 0.02.
    ``LayerNorm``: unit weight, zero bias. Other modules are left alone.

    Args:
        module: the module visited by ``nn.Module.apply``.
    """
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
    elif isinstance(module, nn.LayerNorm):
        if module.weight is not None:
            nn.init.ones_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
