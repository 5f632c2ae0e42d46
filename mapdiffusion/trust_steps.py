"""What :class:`~mapdiffusion.MapDiffusion` does with a trust head's verdict, in training and in
:meth:`~mapdiffusion.MapDiffusion.refine`: the verdict itself behind the fitted scene gate, the fitted
end stage on the maps the gate opens, the fitted spread calibrator, and the head's loss.

Each function takes the model it serves as its first argument, with the latents and the masks tuple
``(element_mask, point_mask, cond, cond_mask, element_class, *context)`` that ``MapDiffusion`` builds.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from mapdiffusion.denoisers.trust import ONLINE, SMOOTHED_ONLINE, smoothed
from mapdiffusion.end_stage import move_ends
from mapdiffusion.spread_calibration import calibration_features


class Verdict(NamedTuple):
    """The trust head's verdict on a map at the deterministic start.

    Shapes:
        x0 ``(B, N, P, L)`` latent; trust ``(B, N)``; spread ``(B, N, P)`` (m); choice ``(B, N)``
        int; opened and gate_probability ``(B,)``, None without a (fitted) gate.
    """

    x0: torch.Tensor
    trust: torch.Tensor
    spread: torch.Tensor
    choice: torch.Tensor
    opened: torch.Tensor | None
    gate_probability: torch.Tensor | None


def judge(model, z: torch.Tensor, masks: tuple):
    """The first-step ``x̂_0`` at the deterministic start and the trust head's verdict on it:
    ``(x̂_0, logits (B, N, C), log_spread (B, N, P))``."""
    x0 = model._x0_at_start(z, masks)
    logits, log_spread = model.trust(z, x0 - z, masks[0], masks[1], masks[4])
    return x0, logits, log_spread


def candidates(model, z: torch.Tensor, refined: torch.Tensor, point_mask: torch.Tensor) -> torch.Tensor:
    """``(B, N, C, P, D)``: the latent of each candidate, in the order of ``CANDIDATES``."""
    cands = [z, refined]
    if model.config.trust.smoothing > 0:
        cands += [smoothed(c, point_mask, model.config.trust, model.codec.scale) for c in (z, refined)]
    return torch.stack(cands, dim=2)


def pick(cands: torch.Tensor, choice: torch.Tensor) -> torch.Tensor:
    """The latent ``(B, N, P, D)`` of each element's chosen candidate."""
    index = choice[:, :, None, None, None].expand(-1, -1, 1, *cands.shape[3:])
    return cands.gather(2, index)[:, :, 0]


def verdict(model, online: torch.Tensor, z: torch.Tensor, masks: tuple, scene_gate: bool) -> Verdict:
    """The head's choice per element (behind the scene gate if ``scene_gate`` and the model has
    one), the trust ``1 − p(online)`` and the head's per-point spread."""
    element_mask, point_mask = masks[0], masks[1]
    x0, logits, log_spread = judge(model, z, masks)
    trust = (1 - torch.softmax(logits, -1)[..., ONLINE]).masked_fill(~element_mask, 0.0)
    spread = torch.exp(log_spread).masked_fill(~(point_mask & element_mask[..., None]), 0.0)
    choice = logits.argmax(-1)
    opened = probability = None
    if scene_gate and model.scene_gate is not None:
        gate = model.scene_gate
        if bool(gate.fitted):  # is_open, keeping the probability for the calibrator
            probability = gate.probability(online, element_mask, point_mask)
            opened = probability > gate.threshold
        else:
            opened = gate.is_open(online, element_mask, point_mask)
        choice = gate.gate(choice, logits, online, element_mask, point_mask, opened)
    return Verdict(x0, trust, spread, choice, opened, probability)


def end_stage(model, online, x, z, cands, choice, opened, masks, refined, changed, spread=None):
    """The fitted end stage on the maps the gate opened (all maps when ``opened`` is None): each
    element it moves becomes the online side of ``choice`` with its ends moved, and its points'
    spread the stage's. Returns ``(refined, changed, moves (B, N, 2), spread, the stage's spread
    (B, N, P) of every element it can move, moved or not)``."""
    element_mask, point_mask, element_class = masks[0], masks[1], masks[4]
    moves, end_spread = model.end_stage.moves_and_spread(online, element_mask, element_class, point_mask)
    if opened is not None:
        moves = moves * opened[:, None, None].to(moves.dtype)
    smooth = choice >= SMOOTHED_ONLINE
    base = online
    if bool(smooth.any()):
        smoothed_online = model.codec.apply_refinement(x, z, cands[:, :, SMOOTHED_ONLINE])
        base = torch.where(smooth[..., None, None], smoothed_online, online)
    moved = (moves != 0).any(-1)
    refined = torch.where(moved[..., None, None], move_ends(base, moves), refined)
    if spread is not None:
        spread = torch.where(moved[..., None], end_spread.to(spread.dtype), spread)
    return refined, changed | moved, moves, spread, end_spread


def calibrate(model, refined, spreads: tuple, moves, gate_probability, choice, masks, use: bool):
    """``(spread, features)``: the fitted spread calibrator's spread of every returned point (when
    ``use``; the returned ``spread`` otherwise) and the features it reads (None without a
    calibrator). ``spreads``: ``(the returned spread, the head's, the end stage's)``, the
    first None without a trust head."""
    spread, head_spread, stage_spread = spreads
    if model.spread_calibrator is None or spread is None:
        return spread, None
    element_mask, point_mask, element_class = masks[0], masks[1], masks[4]
    features = calibration_features(
        refined, head_spread, stage_spread, moves, gate_probability, choice, element_class
    )
    if use and bool(model.spread_calibrator.fitted):
        valid = point_mask & element_mask[..., None]
        spread = model.spread_calibrator.spread(features).to(spread.dtype).masked_fill(~valid, 0.0)
    return spread, features


def trust_loss(model, x, z_online, z_target, target_x, masks, x0=None) -> torch.Tensor:
    """Choice: expected regret (point and segment distances) over the candidates; spreads: Gaussian
    NLL of the returned map's error. ``x0``: the start's detached ``x̂_0`` if the caller has it."""
    element_mask, point_mask = masks[0], masks[1]
    with torch.no_grad():
        if x0 is None:
            x0 = model._x0_at_start(z_online, masks)
        cands = candidates(model, z_online, x0, point_mask)
    logits, *spreads = model.trust(z_online, x0 - z_online, *masks[:2], masks[4], aux=True)
    pm = (point_mask & element_mask[..., None]).to(x.dtype)
    # per-point distance (not squared: a few far-off elements must not outvote many near ones)
    # plus the distance between consecutive-point segments (tangents, so headings count too)
    miss = cands - z_target[:, :, None]
    seg = (pm[..., 1:] * pm[..., :-1])[:, :, None]
    err = (miss.norm(dim=-1) * pm[:, :, None]).sum(-1) + (torch.diff(miss, dim=-2).norm(dim=-1) * seg).sum(-1)
    best = err.min(-1, keepdim=True).values
    span = (err.max(-1).values - best[..., 0]) * element_mask.to(x.dtype)
    regret = (torch.softmax(logits, -1) * (err - best)).sum(-1) * element_mask.to(x.dtype)
    loss = regret.sum() / span.sum().clamp(min=torch.finfo(x.dtype).tiny)
    lin = list(model.codec.linear_dims)
    if lin:
        # the map refine returns: the head's choice behind a fitted gate, then a fitted end stage
        choice = logits.detach().argmax(-1)
        opened = None
        gate = model.scene_gate
        if gate is not None and bool(gate.fitted):
            opened = gate.is_open(x, element_mask, point_mask)
            choice = gate.gate(choice, logits.detach(), x, element_mask, point_mask, opened)
        returned = model.codec.apply_refinement(x, z_online, pick(cands, choice))
        weights = [pm, pm]  # the returned spread, and the auxiliary one (see TrustHead)
        if model.end_stage is not None and bool(model.end_stage.fitted):
            with torch.no_grad():
                none = torch.zeros_like(element_mask)
                returned, moved = end_stage(
                    model, x, x, z_online, cands, choice, opened, masks, returned, none
                )[:2]
            weights[0] = pm * (~moved)[..., None].to(pm.dtype)  # the stage gives the moved ones' spread
        e2 = ((returned - target_x)[..., lin] ** 2).sum(-1)
        for log_spread, w in zip(spreads, weights, strict=False):
            nll = log_spread + 0.5 * e2 * torch.exp(-2 * log_spread)
            loss = loss + (nll * w).sum() / w.sum().clamp(min=1)
    return loss
