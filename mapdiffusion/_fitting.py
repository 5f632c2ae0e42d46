"""What the post-hoc fitters share (:func:`~mapdiffusion.scene_gate.fit_scene_gate`,
:func:`~mapdiffusion.end_stage.fit_end_stage`, :func:`~mapdiffusion.spread_calibration.fit_spread_calibrator`):
their input checks, and fitting one small MLP on a table of features by minibatch Adam."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn


def check_table(features: torch.Tensor, width: int, targets: torch.Tensor, name: str, what: str) -> None:
    """``features (S, width)`` and ``targets (S,)`` (called ``name``) of ``S`` ``what`` s, finite.

    Raises:
        ValueError: shapes that do not fit, no rows, or NaN / inf.
    """
    if features.dim() != 2 or features.shape[1] != width:
        raise ValueError(f"features must have shape (S, {width}), got {tuple(features.shape)}")
    if targets.shape != (features.shape[0],):
        raise ValueError(f"{name} must have shape ({features.shape[0]},), got {tuple(targets.shape)}")
    if len(features) == 0:
        raise ValueError(f"features must hold at least one {what}")
    if not (torch.isfinite(features).all() and torch.isfinite(targets).all()):
        raise ValueError(f"features and {name} must be finite")


def fit_mlp(
    net: nn.Module,
    batch_loss: Callable[[torch.Tensor], torch.Tensor],
    rows: int,
    steps: int,
    batch_size: int,
    lr: float,
    seed: int,
    weight_decay: float = 0.0,
    cosine: bool = True,
) -> float:
    """Re-initialise every ``nn.Linear`` of ``net`` (PyTorch's uniform bound ``1/sqrt(fan_in)``)
    from ``seed``, then take ``steps`` Adam steps on ``batch_loss(index)`` over minibatches of
    ``batch_size`` of the ``rows`` rows, drawn with replacement from the same generator (cosine
    learning-rate decay unless ``cosine=False``). ``net`` is made trainable whatever a caller froze
    (train-refiner's spread stage freezes all but the spread). Returns the mean loss of the last 100
    steps."""
    gen = torch.Generator().manual_seed(seed)
    for layer in net.modules():
        if isinstance(layer, nn.Linear):
            bound = 1 / math.sqrt(layer.in_features)
            with torch.no_grad():
                layer.weight.uniform_(-bound, bound, generator=gen)
                layer.bias.uniform_(-bound, bound, generator=gen)
    net.requires_grad_(True)
    opt = torch.optim.Adam(net.parameters(), lr, weight_decay=weight_decay)
    decay = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps) if cosine else None
    losses = []
    for _ in range(steps):
        loss = batch_loss(torch.randint(0, rows, (min(batch_size, rows),), generator=gen))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if decay is not None:
            decay.step()
        losses.append(float(loss.detach()))
    tail = losses[-100:]
    return sum(tail) / max(len(tail), 1)
