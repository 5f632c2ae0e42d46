"""What :class:`~mapdiffusion.MapDiffusion` draws for its loss and returns from refine and sample."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class LossDraws:
    """The random draws of one :meth:`MapDiffusion.loss` call, one row per scene.

    Drawn by :meth:`MapDiffusion.draw_loss` and handed back through ``loss(draws=...)``, they let a
    caller fix the randomness of a batch, for instance to draw it once for a global batch and give
    each data-parallel rank its rows (:meth:`rows`), so that the ranks' averaged update equals one
    process on the whole batch.

    Shapes:
        t ``(B,)`` int64 steps in ``[1, t_trunc]``; eps ``(B, N, P, latent_dim)``; start ``(B,)``
        bool (the scenes given the deterministic start) or None when no fraction was asked for.
    """

    t: torch.Tensor
    eps: torch.Tensor
    start: torch.Tensor | None = None

    def rows(self, index) -> LossDraws:
        """The draws of the scenes ``index`` selects (an index tensor, slice or bool mask)."""
        return LossDraws(self.t[index], self.eps[index], None if self.start is None else self.start[index])


@dataclass(frozen=True)
class RefineOutput:
    """Attributes:
    refined: ``(B, N, P, D_in)`` the refined map in physical units; invalid points are returned
        exactly as given.
    timesteps: ``(k + 1,)`` the steps visited, ``t_trunc`` first and ``0`` last.
    refined_elements: ``(B, N)`` bool, the elements that were changed (the others are returned
        bit for bit); ``None`` when every element was refined.
    choice: ``(B, N)`` int, the candidate returned for each element
        (:data:`~mapdiffusion.denoisers.trust.CANDIDATES`: 0 the online element, 1 its refinement,
        2 and 3 the two smoothed); ``None`` without a trust head.
    trust: ``(B, N)`` the trust head's probability that changing an element lowers its error.
    spread: ``(B, N, P)`` the trust head's predicted error ``sqrt(E‖refined - truth‖²)`` of each
        returned point over the codec's linear channels, in their unit (m for Cartesian maps);
        0 at invalid points.
    end_moves: ``(B, N, 2)`` how far the fitted end stage moved each element's start and end (m,
        positive extends; :mod:`mapdiffusion.end_stage`), 0 where it moved nothing; ``None``
        without a fitted end stage.
    spread_features: ``(B, N, P, F)`` what a spread calibrator reads of each point
        (:func:`~mapdiffusion.spread_calibration.calibration_features`, what
        :func:`~mapdiffusion.spread_calibration.fit_spread_calibrator` is fitted on); ``None``
        for a model built without one (``TrustConfig.spread_calibrator``).
    ``trust`` and ``spread`` are ``None`` for a model built without a trust head.
    """

    refined: torch.Tensor
    timesteps: torch.Tensor
    refined_elements: torch.Tensor | None = None
    trust: torch.Tensor | None = None
    spread: torch.Tensor | None = None
    choice: torch.Tensor | None = None
    end_moves: torch.Tensor | None = None
    spread_features: torch.Tensor | None = None


@dataclass(frozen=True)
class SampleOutput:
    """Attributes:
    samples: ``(K, B, N, P, D_in)`` hypotheses.
    mean: ``(B, N, P, D_in)`` their mean (angles: the decoded mean latent).
    spread: ``(B, N, P)`` per-point spread, ``sqrt(mean_k ‖x_k - mean‖²)`` over the codec's linear
        channels, in their unit (m for Cartesian maps).
    timesteps: ``(k + 1,)`` the steps visited.
    """

    samples: torch.Tensor
    mean: torch.Tensor
    spread: torch.Tensor
    timesteps: torch.Tensor
