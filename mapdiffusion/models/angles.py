"""Planar angle helpers in torch, as QCNet's ``utils.geometry`` defines them (radians)."""

from __future__ import annotations

import math

import torch


def wrap_angle(angle: torch.Tensor, min_val: float = -math.pi, max_val: float = math.pi) -> torch.Tensor:
    """Wrap angles (rad) into ``[min_val, max_val)``.

    ``min_val + (angle + max_val) mod (max_val - min_val)``, which for the default range maps
    ``pi`` to ``-pi``.

    Shapes:
        angle: any shape; returns the same shape.
    """
    return min_val + (angle + max_val) % (max_val - min_val)


def angle_between_2d_vectors(ctr_vector: torch.Tensor, nbr_vector: torch.Tensor) -> torch.Tensor:
    """Signed angle (rad, in ``[-pi, pi]``) that rotates ``ctr_vector`` onto ``nbr_vector``.

    ``atan2(ctr x nbr, ctr . nbr)``: positive when ``nbr_vector`` lies counter-clockwise of
    ``ctr_vector``. Only the first two components are used.

    Args:
        ctr_vector: reference direction (need not be unit length).
        nbr_vector: the vector whose bearing is measured.

    Shapes:
        ctr_vector, nbr_vector: ``(..., >=2)``, broadcastable. Returns ``(...)``.
    """
    cross = ctr_vector[..., 0] * nbr_vector[..., 1] - ctr_vector[..., 1] * nbr_vector[..., 0]
    dot = (ctr_vector[..., :2] * nbr_vector[..., :2]).sum(dim=-1)
    return torch.atan2(cross, dot)
