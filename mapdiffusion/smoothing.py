"""A discrete smoothing spline along the points of each element, in torch (Whittaker–Eilers).

For an element's ``P`` points ``x`` (any channels) with valid-point weights ``w`` it returns

    ``y = argmin Σ_i w_i ‖y_i - x_i‖² + λ Σ_i ‖y_{i-1} - 2 y_i + y_{i+1}‖²``
    ``  = (W + λ DᵀD)⁻¹ W x``

with ``D`` the ``(P - 2) × P`` second-difference matrix: the discrete counterpart of a cubic
smoothing spline on points equally spaced along the element (how every reader resamples them). It
is linear, differentiable and exact on straight, evenly spaced elements; ``λ = 0`` returns ``x``.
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


def whittaker_smooth(x: torch.Tensor, point_mask: torch.Tensor, lam: float) -> torch.Tensor:
    """Smooth every element of ``x`` along P; invalid points and elements with fewer than three
    valid points are returned unchanged.

    Args:
        x: the elements, any channels (smooth only channels that are lengths, not angles).
        point_mask: valid points; invalid ones carry no weight.
        lam: smoothing strength ``λ >= 0`` (per point spacing; 0 is the identity).

    Shapes:
        x ``(B, N, P, C)``, point_mask ``(B, N, P)`` → ``(B, N, P, C)``.

    Raises:
        ValueError: a negative or non-finite ``lam``.
    """
    lam = float(lam)
    if not (lam >= 0.0 and lam < float("inf")):
        raise ValueError(f"lam must be a finite number >= 0, got {lam!r}")
    b, n, p, _ = x.shape
    if lam == 0.0 or p < 3 or b * n == 0:
        return x
    d = second_difference_matrix(p, dtype=torch.float64, device=x.device)
    w = rearrange(point_mask, "b n p -> (b n) p").to(torch.float64)
    a = torch.diag_embed(w) + lam * (d.T @ d)
    smooth_ok = w.sum(-1) >= 3
    a = torch.where(smooth_ok[:, None, None], a, torch.eye(p, dtype=a.dtype, device=a.device))
    rhs = w[..., None] * rearrange(x, "b n p c -> (b n) p c").to(torch.float64)
    y = torch.linalg.solve(a, rhs).to(x.dtype)
    y = rearrange(y, "(b n) p c -> b n p c", b=b)
    keep = (point_mask & rearrange(smooth_ok, "(b n) -> b n", b=b)[..., None])[..., None]
    return torch.where(keep, y, x)
