"""Refining a mostly padded map on its valid points: the same numbers, without the padding's work.

A whole QCNet map pads every polygon to the longest, so its ``(B, N, P)`` layout holds a point in a
few percent of its slots. :meth:`~mapdiffusion.MapDiffusion.refine` (deterministic DDIM, no trust
head) then runs here on the valid points alone: the codec, the start noise, the sampler's arithmetic
and the denoiser (:meth:`~mapdiffusion.denoisers.Denoiser.forward_valid`, which the U-Net runs on
its points packed end to end, with no padded map). Every step but the denoiser is per point, and the
denoiser reads no padded slot, so the result is the padded path's, bit for bit.
"""

from __future__ import annotations

import torch

from mapdiffusion import samplers
from mapdiffusion._validation import check_finite, check_mask, check_tensor
from mapdiffusion.denoisers.trust import smooth_linear

SPARSE_FILL = 0.25
"""A map whose valid points fill less than this share of its padded slots is refined here."""

SMOOTHING_BUCKETS = (16, 32, 64, 128)
"""The learned smoothing step solves the spline densely, ``O(P³)`` per element, so rows are solved
in buckets by how far their points reach, and elements reaching past the last bucket (a few long
boundaries of a whole Argoverse 2 log map, of up to 823 points) are returned unsmoothed."""

SMOOTHING_MERGE_WORK = 2**23
"""A bucket's rows join the next bucket's solve when that adds at most this much dense work
(rows × the growth of the cubed length): each solve has a fixed cost of some thirty small kernels
(forward and backward), which a few rows of a longer solve cost less than (a whole Argoverse 2 map:
204 rows reach 16 points, 12 reach 22–90; four solves become two)."""


def is_sparse(point_mask: torch.Tensor) -> bool:
    """Does ``point_mask`` fill less than :data:`SPARSE_FILL` of its slots? (False while traced:
    the choice depends on the data, so traced programs stay padded.)"""
    if torch.compiler.is_compiling():
        return False
    return int(point_mask.sum()) < SPARSE_FILL * point_mask.numel()


def refine_valid_points(model, online, x, masks, num_steps: int, start: str, generator):
    """``model.refine``'s deterministic DDIM on the valid points of ``x``.

    Args:
        model: the :class:`~mapdiffusion.MapDiffusion`.
        online: the map as the caller gave it (its padded slots are returned as given).
        x: the checked map, zero at padded slots.
        masks: the denoiser's masks and conditions, ``point_mask`` second.
        start: ``"deterministic"`` or ``"noised"``; the noise is drawn for the padded map, as the
            padded path draws it, so seeded results are the same.

    Shapes:
        online, x: ``(B, N, P, D)``. Returns ``(refined (B, N, P, D), timesteps)``.
    """
    d = x.size(-1)
    slot = masks[1].reshape(-1).nonzero().squeeze(1)
    refined, timesteps = refine_points(
        model, x.reshape(-1, d)[slot], slot, masks, num_steps, start, generator
    )
    return online.reshape(-1, d).index_copy(0, slot, refined).view(online.shape), timesteps


def refine_points(model, values, slot, masks, num_steps: int, start: str, generator):
    """:func:`refine_valid_points` given the valid points alone: ``values`` ``(V, D)`` at the flat
    ``slot`` ``(V,)`` (increasing) of a padded map whose ``point_mask`` is ``masks[1]``. Returns
    ``(refined (V, D), timesteps)``; no padded map is built (but for the noise of a noised start)."""
    b, n, p = masks[1].shape
    z = model.codec.encode(values)
    x_start = z
    if start == "noised":
        eps = torch.randn((b, n, p, z.size(-1)), generator=generator, dtype=z.dtype).to(z.device)
        x_start = z + model.noise_scale() * eps.reshape(-1, z.size(-1))[slot]
    if values.shape[0] == 0:  # no valid point (every element masked): nothing to refine
        return values.clone(), model.truncation.inference_timesteps(num_steps)

    def denoise(xs, t):  # model._x0_hat on the valid points; every element is at the same step
        ab = model.schedule.alpha_bar(t[:1], like=xs[None])[0]
        raw = model.denoiser.forward_valid(ab.sqrt() * xs, slot, t[:1].expand(b), *masks)
        return model._x0_from(xs, raw, t[:1], ab)

    grid = model.truncation.inference_timesteps(num_steps)
    out = samplers.ddim(denoise, x_start, grid, model.schedule)
    latent = model.smoothing_step_valid(out.sample, slot, (b, n, p))
    return model.codec.apply_refinement(values, z, latent), out.timesteps


def refine_flat(
    model, values, slot, element_mask, point_mask, num_steps: int, start: str, generator, direct: bool = True
):
    """:meth:`~mapdiffusion.MapDiffusion.refine_points`: the checks, then the valid-points path (no
    trust head, ``direct``: ``refine`` not overridden; a dense map too, such as QCNet's pl2pl sets,
    which then skip the padded map's checks, fill and codec work) or ``model.refine`` on the padded
    map built from ``values``."""
    d = model.codec.input_dim
    if start not in ("deterministic", "noised"):
        raise ValueError(f"start must be 'deterministic' or 'noised', got {start!r}")
    check_tensor("values", values, 2, f"(V, D={d})")
    if values.size(-1) != d:
        raise ValueError(
            f"values must have shape (V, D={d}) for the {model.codec.name} codec, got {tuple(values.shape)}"
        )
    if not isinstance(point_mask, torch.Tensor) or point_mask.dim() != 3:
        raise ValueError("point_mask must be a bool tensor of shape (B, N, P)")
    b, n, p = point_mask.shape
    check_mask("point_mask", point_mask, (b, n, p), "(B, N, P)", values.device)
    check_mask("element_mask", element_mask, (b, n), "(B, N)", values.device)
    valid = point_mask & element_mask[..., None]
    v = values.size(0)
    if not isinstance(slot, torch.Tensor) or slot.dtype != torch.long or tuple(slot.shape) != (v,):
        raise ValueError(f"slot must be a long tensor of shape (V={v},), the flat index of each value")
    count = int(valid.sum())
    inside = bool(((slot >= 0) & (slot < b * n * p)).all())
    if not inside or count != v or not bool(valid.reshape(-1)[slot].all()):
        raise ValueError(
            f"slot must index each of the {count} valid points (point_mask & element_mask) once, got {v} slots"
        )
    check_finite("values", values)
    model._check_fits("values", values, p)
    if v == 0:
        return values.clone()
    order = None
    if not bool((slot[1:] > slot[:-1]).all()):
        order = torch.argsort(slot)
        slot, values = slot[order], values[order]
        if not bool((slot[1:] > slot[:-1]).all()):
            raise ValueError("slot must index each valid point once, got a slot twice")
    if direct and model.trust is None and not torch.compiler.is_compiling():  # sparse or dense
        masks = (element_mask, valid, None, None, None, None, None)
        refined, _ = refine_points(model, values, slot, masks, num_steps, start, generator)
    else:
        padded = values.new_zeros(b * n * p, d).index_copy(0, slot, values).view(b, n, p, d)
        out = model.refine(
            padded, element_mask, point_mask, num_steps=num_steps, start=start, generator=generator
        )
        refined = out.refined.reshape(-1, d)[slot]
    return refined if order is None else torch.empty_like(refined).index_copy(0, order, refined)


def smoothing_delta(
    values: torch.Tensor,
    slot: torch.Tensor,
    shape: tuple[int, int, int],
    lam: float,
    scale: tuple[float, ...],
) -> torch.Tensor:
    """``S_λ(z) - z`` of the learned smoothing step on the valid points of a padded map, each row
    solved in the smallest of :data:`SMOOTHING_BUCKETS` its points reach into (or a longer one, by
    :data:`SMOOTHING_MERGE_WORK`; a row's solve is the same on any length that covers it, its
    padding unweighted); zero for rows of fewer than three points or reaching past the last bucket.

    Args:
        values: the valid points' latent values, in the order of ``slot``.
        slot: each valid point's flat index into ``B * N * P``, increasing.
        shape: ``(B, N, P)`` of the padded map.
        lam, scale: :func:`~mapdiffusion.denoisers.trust.smooth_linear`'s strength per length
            cubed and the codec's physical unit per latent unit of its linear channels.

    Shapes:
        values ``(V, D)``, slot ``(V,)`` → ``(V, D)``.
    """
    b, n, p = shape
    element, position = slot // p, slot % p
    reach = torch.zeros(b * n, dtype=torch.long, device=slot.device)
    reach = reach.scatter_reduce(0, element, position + 1, "amax")
    count = torch.bincount(element, minlength=b * n)
    delta = torch.zeros_like(values)
    for rows in _buckets(reach, count):  # each dense solve is its own size
        length, num_rows = int(reach[rows].max()), int(rows.sum())
        rank = torch.cumsum(rows, 0) - 1
        take = rows[element].nonzero().squeeze(1)
        where = rank[element[take]] * length + position[take]
        part = values.new_zeros(num_rows * length, values.size(-1)).index_copy(0, where, values[take])
        mask = torch.zeros(num_rows * length, dtype=torch.bool, device=slot.device).index_fill(0, where, True)
        part, mask = part.view(num_rows, 1, length, -1), mask.view(num_rows, 1, length)
        smooth = smooth_linear(part, mask, lam, "length", scale)
        delta = delta.index_copy(0, take, (smooth - part).reshape(num_rows * length, -1)[where])
    return delta


def _buckets(reach: torch.Tensor, count: torch.Tensor) -> list[torch.Tensor]:
    """The rows of each solve: :data:`SMOOTHING_BUCKETS` by reach, a bucket joined to the next
    while that adds at most :data:`SMOOTHING_MERGE_WORK`. Shapes: ``(B·N,)`` → a list of ``(B·N,)`` bool."""
    groups, low = [], 2
    for high in SMOOTHING_BUCKETS:
        rows = (reach > low) & (reach <= high) & (count >= 3)
        low = high
        if bool(rows.any()):
            groups.append((rows, int(rows.sum()), int(reach[rows].max())))
    out = []
    for rows, num, length in groups:
        if out and out[-1][1] * (length**3 - out[-1][2] ** 3) <= SMOOTHING_MERGE_WORK:
            rows, num = rows | out[-1][0], num + out[-1][1]
            out.pop()
        out.append((rows, num, length))
    return [rows for rows, _, _ in out]
