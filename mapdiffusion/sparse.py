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
from mapdiffusion.denoisers.trust import smooth_linear

SPARSE_FILL = 0.25
"""A map whose valid points fill less than this share of its padded slots is refined here."""

SMOOTHING_BUCKETS = (16, 32, 64, 128)
"""The learned smoothing step solves the spline densely, ``O(P³)`` per element, so rows are solved
in buckets by how far their points reach, and elements reaching past the last bucket (a few long
boundaries of a whole Argoverse 2 log map, of up to 823 points) are returned unsmoothed."""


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
    b, n, p, d = x.shape
    slot = masks[1].reshape(-1).nonzero().squeeze(1)
    x_valid = x.reshape(-1, d)[slot]
    z = model.codec.encode(x_valid)
    x_start = z
    if start == "noised":
        eps = torch.randn((b, n, p, z.size(-1)), generator=generator, dtype=z.dtype).to(z.device)
        x_start = z + model.noise_scale() * eps.reshape(-1, z.size(-1))[slot]

    def denoise(xs, t):  # model._x0_hat on the valid points; every element is at the same step
        ab = model.schedule.alpha_bar(t[:1], like=xs[None])[0]
        raw = model.denoiser.forward_valid(ab.sqrt() * xs, slot, t[:1].expand(b), *masks)
        return model._x0_from(xs, raw, t[:1], ab)

    grid = model.truncation.inference_timesteps(num_steps)
    out = samplers.ddim(denoise, x_start, grid, model.schedule)
    latent = model.smoothing_step_valid(out.sample, slot, (b, n, p))
    refined = model.codec.apply_refinement(x_valid, z, latent)
    return online.reshape(-1, d).index_copy(0, slot, refined).view(online.shape), out.timesteps


def smoothing_delta(
    values: torch.Tensor,
    slot: torch.Tensor,
    shape: tuple[int, int, int],
    lam: float,
    scale: tuple[float, ...],
) -> torch.Tensor:
    """``S_λ(z) - z`` of the learned smoothing step on the valid points of a padded map, each row
    solved in the smallest of :data:`SMOOTHING_BUCKETS` its points reach into; zero for rows of
    fewer than three points or reaching past the last bucket.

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
    delta, low = torch.zeros_like(values), 2
    for high in SMOOTHING_BUCKETS:  # each bucket's dense solve is its own size
        rows = (reach > low) & (reach <= high) & (count >= 3)
        low = high
        if not bool(rows.any()):
            continue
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
