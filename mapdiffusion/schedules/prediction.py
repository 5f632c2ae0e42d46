"""What the denoiser predicts (x0, ε or v) and the conversions between the three.

With ``a = sqrt(ᾱ_t)`` and ``b = sqrt(1 - ᾱ_t)`` the forward process is ``x_t = a·x_0 + b·ε`` and
``v = a·ε - b·x_0`` (Salimans & Ho, 2022). Given ``x_t`` any one of ``x_0``, ``ε``, ``v`` fixes the
other two:

* ``x_0 = (x_t - b·ε) / a``,  ``ε = (x_t - a·x_0) / b``;
* ``x_0 = a·x_t - b·v``,      ``ε = b·x_t + a·v``.

Divisions by ``a`` or ``b`` are ill-posed at ``ᾱ_t = 0`` or ``ᾱ_t = 1``; there the denominators are
clamped to ``1e-12`` so results stay finite (a truncated sampler never visits those steps).
"""

from __future__ import annotations

import enum

import torch

_TINY = 1e-12


class Prediction(str, enum.Enum):
    """The denoiser's target. ``x0`` is the paper's (eq. 7) and the default."""

    X0 = "x0"
    EPSILON = "epsilon"
    V = "v"


def _ab(alpha_bar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return alpha_bar.sqrt(), (1 - alpha_bar).clamp(min=0).sqrt()


def x0_from_eps(x_t: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    a, b = _ab(alpha_bar)
    return (x_t - b * eps) / a.clamp(min=_TINY)


def eps_from_x0(x_t: torch.Tensor, x0: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    a, b = _ab(alpha_bar)
    return (x_t - a * x0) / b.clamp(min=_TINY)


def v_from_x0_eps(x0: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    a, b = _ab(alpha_bar)
    return a * eps - b * x0


def x0_from_v(x_t: torch.Tensor, v: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    a, b = _ab(alpha_bar)
    return a * x_t - b * v


def eps_from_v(x_t: torch.Tensor, v: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    a, b = _ab(alpha_bar)
    return b * x_t + a * v


def to_x0(
    prediction: torch.Tensor, x_t: torch.Tensor, alpha_bar: torch.Tensor, kind: Prediction | str
) -> torch.Tensor:
    """The ``x_0`` implied by a prediction of the given kind.

    Shapes:
        prediction, x_t: ``(B, ...)``; alpha_bar broadcastable to them.
    """
    kind = Prediction(kind)
    if kind is Prediction.X0:
        return prediction
    if kind is Prediction.EPSILON:
        return x0_from_eps(x_t, prediction, alpha_bar)
    return x0_from_v(x_t, prediction, alpha_bar)


def from_x0(
    x0: torch.Tensor, x_t: torch.Tensor, alpha_bar: torch.Tensor, kind: Prediction | str
) -> torch.Tensor:
    """The prediction of the given kind that corresponds to ``x_0`` at ``x_t`` (inverse of :func:`to_x0`)."""
    kind = Prediction(kind)
    if kind is Prediction.X0:
        return x0
    eps = eps_from_x0(x_t, x0, alpha_bar)
    if kind is Prediction.EPSILON:
        return eps
    return v_from_x0_eps(x0, eps, alpha_bar)
