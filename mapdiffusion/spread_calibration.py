"""The spread calibrator: one model of each returned point's error, over what ``refine()`` knows.

With a scene gate and an end stage a refined map holds points of two kinds: the trust head's
choice, whose spread the head predicts, and elements the end stage moved, whose spread the stage
predicts from its residuals at the ends alone. The two are fitted apart, on different errors (the
head: each point's, by a Gaussian likelihood; the stage: the move at each end, by a quantile), so
their scales do not agree and the error across a moved element (its offset or its bend, which the
head sees and the stage does not) is lost. Ranked together, the points' spreads then order the
error worse than either alone.

The calibrator reads, per point (:func:`calibration_features`): the head's spread (log), the stage's
spread (log; 0 where it moves nothing), whether the element was moved, how far each end moved and
how far the point lies from either end, the element's length and class, the point's range from
the map's origin, the scene gate's probability that the map is truncated, and the head's choice.
A small MLP maps that to the log of the point's RMS error, fitted after the gate and the end stage
by the same Gaussian likelihood as the head's spread (:func:`fit_spread_calibrator`), on simulated
maps the refiner returns whose ground truth is known. It changes the spread alone, never a point,
and an unfitted calibrator changes nothing.

Shapes:
    refined ``(B, N, P, D ≥ 2)``; spreads ``(B, N, P)`` (m); moves ``(B, N, 2)`` (m); gate ``(B,)``;
    choice, element_class ``(B, N)`` int → features ``(B, N, P, NUM_FEATURES)``.
"""

from __future__ import annotations

import torch
from torch import nn

from mapdiffusion._fitting import check_table, fit_mlp
from mapdiffusion.denoisers.trust import CANDIDATES

NUM_CLASSES = 4
NUM_FEATURES = 12 + NUM_CLASSES + len(CANDIDATES)
_FLOOR = 1e-3  # m: spreads are read as log(spread + 1 mm)


def calibration_features(
    refined: torch.Tensor,
    head_spread: torch.Tensor,
    stage_spread: torch.Tensor | None,
    moves: torch.Tensor | None,
    gate: torch.Tensor | None,
    choice: torch.Tensor,
    element_class: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-point features of a refined map (see the module doc); an absent stage, moves or gate
    reads as 0. Classes outside ``[0, NUM_CLASSES)`` read as none."""
    b, n, p = refined.shape[:3]
    dtype = refined.dtype
    zeros = refined.new_zeros(b, n, p)
    stage_spread = zeros if stage_spread is None else stage_spread.to(dtype)
    moves = refined.new_zeros(b, n, 2) if moves is None else moves.to(dtype)
    gate = refined.new_zeros(b) if gate is None else gate.to(dtype)
    w = torch.linspace(0.0, 1.0, p, dtype=dtype, device=refined.device).expand(b, n, p)
    ms, me = moves[..., :1].abs(), moves[..., 1:].abs()
    moved = (moves != 0).any(-1, keepdim=True).to(dtype).expand(b, n, p)
    seg = (refined[:, :, 1:, :2] - refined[:, :, :-1, :2]).norm(dim=-1).sum(-1, keepdim=True)
    cols = [
        torch.log(head_spread.to(dtype) + _FLOOR),
        torch.log(stage_spread + _FLOOR),
        moved,
        (stage_spread > 0).to(dtype),
        w,
        torch.minimum(w, 1 - w),
        torch.log1p(ms).expand(b, n, p),
        torch.log1p(me).expand(b, n, p),
        torch.log1p(ms * (1 - w) + me * w),
        torch.log(seg.clamp(min=0.1)).expand(b, n, p),
        refined[..., :2].norm(dim=-1),
        gate[:, None, None].expand(b, n, p),
    ]
    cls = (
        torch.zeros(b, n, dtype=torch.long, device=refined.device) if element_class is None else element_class
    )
    cols += [(cls == c).to(dtype)[..., None].expand(b, n, p) for c in range(NUM_CLASSES)]
    cols += [(choice == c).to(dtype)[..., None].expand(b, n, p) for c in range(len(CANDIDATES))]
    return torch.stack(cols, -1)


class SpreadCalibrator(nn.Module):
    """An MLP from :func:`calibration_features` to each point's spread (m, see the module doc).

    ``spread(features (..., NUM_FEATURES))`` → ``(...)``; an unfitted calibrator is never applied
    (``fitted`` is False until :func:`fit_spread_calibrator` ran).
    """

    def __init__(self, hidden_dim: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(NUM_FEATURES, hidden_dim),
            nn.SiLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.SiLU(),
            nn.Linear(hidden_dim, 1),
        )
        self.register_buffer("mean", torch.zeros(NUM_FEATURES))
        self.register_buffer("std", torch.ones(NUM_FEATURES))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def log_spread(self, features: torch.Tensor) -> torch.Tensor:
        x = (features.to(self.mean.dtype) - self.mean) / self.std
        return self.net(x)[..., 0].clamp(-12.0, 6.0)

    def spread(self, features: torch.Tensor) -> torch.Tensor:
        return torch.exp(self.log_spread(features))


def fit_spread_calibrator(
    calibrator: SpreadCalibrator,
    features: torch.Tensor,
    errors: torch.Tensor,
    steps: int = 2000,
    batch_size: int = 4096,
    lr: float = 3e-3,
    seed: int = 0,
) -> float:
    """Fit ``calibrator`` on ``features (S, NUM_FEATURES)`` of ``S`` returned points and their
    errors ``(S,)`` (m, ``‖refined − truth‖``) by the Gaussian likelihood of the trust head's spread
    (``log σ + e² / 2σ²``, so ``σ`` is the RMS error); Adam, cosine decay. Returns the mean loss of
    the last 100 steps.

    Raises:
        ValueError: shapes that do not fit, NaN / inf, or no points.
    """
    check_table(features, NUM_FEATURES, errors, "errors", "point")
    x = features.detach().to(calibrator.mean.dtype)
    e2 = errors.detach().to(x.dtype) ** 2
    with torch.no_grad():
        calibrator.mean.copy_(x.mean(0))
        calibrator.std.copy_(x.std(0, correction=0) + 1e-6)

    def batch_loss(idx):
        log_s = calibrator.log_spread(x[idx])
        return (log_s + 0.5 * e2[idx] * torch.exp(-2 * log_s)).mean()

    loss = fit_mlp(calibrator.net, batch_loss, len(x), steps, batch_size, lr, seed)
    calibrator.fitted.fill_(True)
    return loss
