"""A discrete smoothing spline along the points of each element, in torch (Whittaker–Eilers).

For an element's ``P`` points ``x`` (any channels) with valid-point weights ``w`` it returns

    ``y = argmin Σ_i w_i ‖y_i - x_i‖² + λ Σ_i ‖y_{i-1} - 2 y_i + y_{i+1}‖²``
    ``  = (W + λ DᵀD)⁻¹ W x``

with ``D`` the ``(P - 2) × P`` second-difference matrix: the discrete counterpart of a cubic
smoothing spline on points equally spaced along the element (how every reader resamples them). It
is linear, differentiable and exact on straight, evenly spaced elements; ``λ = 0`` returns ``x``.

``λ`` is per point spacing: the same ``λ`` smooths a 5 m crossing and a 60 m boundary of 20 points
each alike, per point. A cubic smoothing spline over arc length, ``Σ‖p_i - f(s_i)‖² + λ_s ∫‖f''‖²
ds``, penalises per metre instead: with spacing ``h`` its second-derivative term is ``Σ‖Δ²y‖² /
h³``. :func:`length_lambda` turns such a ``λ_s`` (in the cube of the points' unit, m³) into each
element's per-spacing ``λ = λ_s / h³``, so that short, densely sampled elements, whose jitter is
large against their spacing, are smoothed as hard per metre as long ones.
"""

from __future__ import annotations

import torch
from einops import rearrange


def second_difference_matrix(num_points: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """``D``, ``(P - 2, P)``: row ``i`` is ``[.., 1, -2, 1, ..]`` at columns ``i .. i + 2``."""
    d = torch.zeros(max(num_points - 2, 0), num_points, dtype=dtype, device=device)
    idx = torch.arange(max(num_points - 2, 0), device=device)
    d[idx, idx], d[idx, idx + 1], d[idx, idx + 2] = 1.0, -2.0, 1.0
    return d


_MAX_LAMBDA = 1e6  # per spacing: beyond it the result is the straight-line fit to rounding


def element_spacing(x: torch.Tensor, point_mask: torch.Tensor) -> torch.Tensor:
    """Each element's mean distance between consecutive valid points, in the unit of ``x``; 0 for
    an element with fewer than two.

    Shapes:
        x ``(B, N, P, C)``, point_mask ``(B, N, P)`` → ``(B, N)``.
    """
    both = point_mask[..., 1:] & point_mask[..., :-1]
    step = torch.diff(x, dim=-2).norm(dim=-1) * both.to(x.dtype)
    return step.sum(-1) / both.sum(-1).clamp(min=1).to(x.dtype)


def length_lambda(x: torch.Tensor, point_mask: torch.Tensor, lam: float) -> torch.Tensor:
    """Per-element ``λ`` (per point spacing) of a smoothing spline whose strength ``lam`` is per
    unit of length: ``lam / h³`` with ``h`` the element's :func:`element_spacing`, capped where an
    element's points (nearly) coincide.

    Args:
        x: the elements, in the unit ``lam`` is given in (m for ``lam`` in m³).
        point_mask: valid points.
        lam: smoothing strength ``>= 0`` in the cube of the unit of ``x``.

    Shapes:
        x ``(B, N, P, C)``, point_mask ``(B, N, P)`` → ``(B, N)``.
    """
    lam = _check_lambda(lam)
    h = element_spacing(x.detach().to(torch.float64), point_mask)
    return (lam / h.clamp(min=1e-12) ** 3).clamp(max=_MAX_LAMBDA)


def _check_lambda(lam) -> float:
    lam = float(lam)
    if not (lam >= 0.0 and lam < float("inf")):
        raise ValueError(f"lam must be a finite number >= 0, got {lam!r}")
    return lam


def whittaker_smooth(x: torch.Tensor, point_mask: torch.Tensor, lam: float | torch.Tensor) -> torch.Tensor:
    """Smooth every element of ``x`` along P; invalid points and elements with fewer than three
    valid points are returned unchanged.

    Args:
        x: the elements, any channels (smooth only channels that are lengths, not angles).
        point_mask: valid points; invalid ones carry no weight.
        lam: smoothing strength ``λ >= 0`` (per point spacing; 0 is the identity): one number, or
            one per element ``(B, N)`` (for instance from :func:`length_lambda`).

    Shapes:
        x ``(B, N, P, C)``, point_mask ``(B, N, P)`` → ``(B, N, P, C)``.

    Raises:
        ValueError: a negative or non-finite ``lam``, or a ``lam`` tensor not of shape ``(B, N)``.
    """
    b, n, p, _ = x.shape
    if isinstance(lam, torch.Tensor):
        if lam.shape != (b, n):
            raise ValueError(
                f"lam must be a number or one per element, shape {(b, n)}, got {tuple(lam.shape)}"
            )
        tracing = torch.compiler.is_compiling() or torch.jit.is_tracing()
        if not tracing and not bool(((lam >= 0) & torch.isfinite(lam)).all()):
            raise ValueError("lam must be finite numbers >= 0, got a negative or non-finite entry")
        lam_el = rearrange(lam.to(torch.float64), "b n -> (b n)")[:, None, None]
    else:
        lam = _check_lambda(lam)
        if lam == 0.0:
            return x
        lam_el = lam
    if p < 3 or b * n == 0:
        return x
    d = second_difference_matrix(p, dtype=torch.float64, device=x.device)
    w = rearrange(point_mask, "b n p -> (b n) p").to(torch.float64)
    a = torch.diag_embed(w) + lam_el * (d.T @ d)
    smooth_ok = w.sum(-1) >= 3
    a = torch.where(smooth_ok[:, None, None], a, torch.eye(p, dtype=a.dtype, device=a.device))
    rhs = w[..., None] * rearrange(x, "b n p c -> (b n) p c").to(torch.float64)
    y = torch.linalg.solve(a, rhs).to(x.dtype)
    y = rearrange(y, "(b n) p c -> b n p c", b=b)
    keep = (point_mask & rearrange(smooth_ok, "(b n) -> b n", b=b)[..., None])[..., None]
    return torch.where(keep, y, x)
