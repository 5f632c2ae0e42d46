"""Input checks shared by the public entry points: errors name the argument and the expected shape."""

from __future__ import annotations

import torch


def check_tensor(name: str, x: object, rank: int, shape_text: str) -> torch.Tensor:
    """``x`` must be a floating-point tensor of the given rank."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {shape_text}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor of shape {shape_text}, got dtype {x.dtype}")
    if x.dim() != rank:
        raise ValueError(f"{name} must have shape {shape_text}, got {tuple(x.shape)} (rank {x.dim()})")
    return x


def check_mask(
    name: str, mask: object, shape: tuple[int, ...], shape_text: str, device: torch.device
) -> torch.Tensor:
    """``mask`` must be a bool tensor of exactly ``shape`` on ``device``."""
    if not isinstance(mask, torch.Tensor):
        raise TypeError(
            f"{name} must be a bool torch.Tensor of shape {shape_text}, got {type(mask).__name__}"
        )
    if mask.dtype != torch.bool:
        raise TypeError(f"{name} must have dtype torch.bool (True = valid), got {mask.dtype}")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {shape_text} = {tuple(shape)}, got {tuple(mask.shape)}")
    if mask.device != device:
        raise ValueError(f"{name} is on {mask.device} but the map is on {device}; move both to one device")
    return mask


def check_finite(name: str, x: torch.Tensor, valid: torch.Tensor | None = None) -> None:
    """No NaN or inf in the valid entries of ``x`` (``valid`` broadcasts over trailing dims)."""
    bad = ~torch.isfinite(x)
    if valid is not None:
        bad = bad & valid.reshape(valid.shape + (1,) * (x.dim() - valid.dim()))
    if bool(bad.any()):
        where = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(f"{name} holds NaN or inf at valid entries, first at index {where}")


def check_same(name: str, x: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    """``x`` must share dtype and device with ``ref``."""
    if x.dtype != ref.dtype:
        raise TypeError(f"{name} has dtype {x.dtype} but {ref_name} has {ref.dtype}; use one dtype")
    if x.device != ref.device:
        raise ValueError(f"{name} is on {x.device} but {ref_name} is on {ref.device}; use one device")


def resolve_masks(
    sample: torch.Tensor, element_mask: torch.Tensor | None, point_mask: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Check the masks of a ``(B, N, P, D)`` map and return ``(element_mask, point_mask)``.

    A missing mask means all valid; the returned point mask is already combined with the element
    mask, so a point is valid only when its element is.
    """
    b, n, p, _ = sample.shape
    if element_mask is None:
        element_mask = torch.ones(b, n, dtype=torch.bool, device=sample.device)
    check_mask("element_mask", element_mask, (b, n), "(B, N)", sample.device)
    if point_mask is None:
        point_mask = torch.ones(b, n, p, dtype=torch.bool, device=sample.device)
    check_mask("point_mask", point_mask, (b, n, p), "(B, N, P)", sample.device)
    return element_mask, point_mask & element_mask[..., None]


def check_context(
    context: torch.Tensor | None, context_mask: torch.Tensor | None, batch: int, dim: int, what: str = ""
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Check context polylines ``(B, M, S, D)`` and their ``(B, M, S)`` mask; zero the masked points.

    ``what`` ends the shape error (e.g. which codec asks for ``D``).
    """
    if context is None:
        if context_mask is not None:
            raise ValueError("context_mask was given without context_polylines")
        return None, None
    check_tensor("context_polylines", context, 4, f"(B={batch}, M, S, D={dim})")
    if context.shape[0] != batch or context.shape[-1] != dim:
        raise ValueError(
            f"context_polylines must have shape (B={batch}, M, S, D={dim}){what}, got {tuple(context.shape)}"
        )
    if context_mask is None:
        context_mask = torch.ones(context.shape[:3], dtype=torch.bool, device=context.device)
    check_mask("context_mask", context_mask, tuple(context.shape[:3]), "(B, M, S)", context.device)
    check_finite("context_polylines", context, context_mask)
    return context.masked_fill(~context_mask[..., None], 0.0), context_mask


def check_condition(
    cond: torch.Tensor | None, cond_mask: torch.Tensor | None, batch: int, cond_dim: int, ref: torch.Tensor
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Check condition tokens ``(B, M, C)`` and their ``(B, M)`` mask."""
    if cond is None:
        if cond_mask is not None:
            raise ValueError("cond_mask was given without cond")
        return None, None
    if cond_dim == 0:
        raise ValueError("cond was given but this denoiser was built with cond_dim=0 (no condition path)")
    check_tensor("cond", cond, 3, f"(B, M, C={cond_dim})")
    if cond.shape[0] != batch or cond.shape[2] != cond_dim:
        raise ValueError(f"cond must have shape (B={batch}, M, C={cond_dim}), got {tuple(cond.shape)}")
    check_same("cond", cond, "sample", ref)
    if cond_mask is None:
        cond_mask = torch.ones(cond.shape[:2], dtype=torch.bool, device=cond.device)
    check_mask("cond_mask", cond_mask, tuple(cond.shape[:2]), "(B, M)", cond.device)
    check_finite("cond", cond, cond_mask)
    return cond, cond_mask
