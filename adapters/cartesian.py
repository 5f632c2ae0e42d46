"""Refine Cartesian polylines ``(B, N, P, 2)`` before any polyline encoder that takes them.

Online mappers (MapTR, StreamMapNet) output map elements as point sequences in the ego frame;
HiVT-, DenseTNT- or LaneGCN-style predictors encode such polylines. :class:`PolylineRefiner` wraps
the encoder module instance (composition; the encoder is not copied or changed): on every call it
refines the polylines with a :class:`~mapdiffusion.MapDiffusion` and calls the encoder with them,
optionally handing on the per-point spread of K diffusion samples as an uncertainty.

A freshly built refiner is the identity, so the wrapped encoder's output equals the encoder's own
bit for bit (unless the spread is passed, which changes the encoder's input by construction);
refinement keeps the autograd graph, so a host loss trains the denoiser too.

Wrapping a host::

    from mapdiffusion import MapDiffusion, MapDiffusionConfig, cartesian
    from mapdiffusion.adapters.cartesian import PolylineRefiner

    diffusion = MapDiffusion(MapDiffusionConfig(codec=cartesian((30.0, 15.0))))
    model = PolylineRefiner(encoder, diffusion, pass_spread=True, spread_as="channel")
    features = model(polylines, element_mask, point_mask)   # encoder sees (B, N, P, 3)
    loss = host_loss(features) + model.diffusion_loss(polylines, gt_polylines, element_mask)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from mapdiffusion.diffusion import MapDiffusion

SPREAD_AS = ("keyword", "channel")


@dataclass(frozen=True)
class RefinedPolylines:
    """Attributes:
    polylines: ``(B, N, P, D)`` refined polylines (m); invalid points as given.
    spread: ``(B, N, P)`` per-point spread (m) of the diffusion samples, 0 at invalid points;
        None when not asked for.
    """

    polylines: torch.Tensor
    spread: torch.Tensor | None


class PolylineRefiner(nn.Module):
    """An encoder of polylines ``(B, N, P, D)`` whose input is refined by map diffusion.

    The encoder is called as ``encoder(refined, element_mask, point_mask, *encoder_args,
    **encoder_kwargs)`` (the two masks left out when ``pass_masks`` is False; a mask not given is
    passed as None). With ``pass_spread`` the per-point spread ``(B, N, P)`` of
    ``num_samples`` diffusion samples of the online map (see
    :meth:`~mapdiffusion.MapDiffusion.sample`; m for a Cartesian codec) is handed on as
    uncertainty, either

    * ``spread_as="keyword"``: as the extra keyword argument ``spread_key`` (``uncertainty=``), or
    * ``spread_as="channel"``: as a last channel, so the encoder sees ``(B, N, P, D + 1)``.

    The spread costs ``num_samples`` more denoiser passes per call. A ``diffusion`` built with a
    trust head (``MapDiffusionConfig(trust=...)``) hands on its predicted per-point error instead
    (:attr:`~mapdiffusion.RefineOutput.spread`, trained against the actual error), at no extra cost.

    Args:
        encoder: the host encoder module instance; used as is.
        diffusion: the map-diffusion model; its codec's ``input_dim`` is the ``D`` of the
            polylines.
        num_steps: denoising steps of :meth:`~mapdiffusion.MapDiffusion.refine`.
        start: ``"deterministic"`` or ``"noised"``.
        pass_spread: hand the spread on to the encoder.
        num_samples: ``K``, samples behind the spread.
        spread_as: ``"keyword"`` or ``"channel"``.
        spread_key: the keyword for ``spread_as="keyword"``.
        pass_masks: call the encoder with the two masks after the polylines.
        sampler: ``"ddim"`` or ``"ddpm"``.

    Raises:
        TypeError: ``encoder`` or ``diffusion`` of the wrong type.
        ValueError: an unknown ``spread_as`` or ``num_samples < 1``.
    """

    def __init__(
        self,
        encoder: nn.Module,
        diffusion: MapDiffusion,
        num_steps: int = 1,
        start: str = "deterministic",
        pass_spread: bool = False,
        num_samples: int = 8,
        spread_as: str = "keyword",
        spread_key: str = "uncertainty",
        pass_masks: bool = True,
        sampler: str = "ddim",
    ) -> None:
        super().__init__()
        if not isinstance(encoder, nn.Module):
            raise TypeError(f"encoder must be an nn.Module instance, got {type(encoder).__name__}")
        if not isinstance(diffusion, MapDiffusion):
            raise TypeError(f"diffusion must be a MapDiffusion, got {type(diffusion).__name__}")
        if spread_as not in SPREAD_AS:
            raise ValueError(f"spread_as must be one of {SPREAD_AS}, got {spread_as!r}")
        if not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be an integer >= 1, got {num_samples!r}")
        self.encoder = encoder
        self.diffusion = diffusion
        self.num_steps = num_steps
        self.start = start
        self.pass_spread = pass_spread
        self.num_samples = num_samples
        self.spread_as = spread_as
        self.spread_key = spread_key
        self.pass_masks = pass_masks
        self.sampler = sampler

    def refine(
        self,
        polylines: torch.Tensor,
        element_mask: torch.Tensor | None = None,
        point_mask: torch.Tensor | None = None,
        **refine_kwargs: Any,
    ) -> RefinedPolylines:
        """Refine the polylines (and, with ``pass_spread``, draw the spread) without the encoder.

        Args:
            polylines: online polylines (m).
            element_mask: True for valid elements; all valid when None.
            point_mask: True for valid points; all valid when None.
            refine_kwargs: ``cond``, ``cond_mask``, ``element_class``, ``eta`` or ``generator``
                for :meth:`~mapdiffusion.MapDiffusion.refine` and ``sample``.

        Shapes:
            polylines: ``(B, N, P, D)``; element_mask: ``(B, N)``; point_mask: ``(B, N, P)``.
        """
        out = self.diffusion.refine(
            polylines,
            element_mask,
            point_mask,
            num_steps=self.num_steps,
            start=self.start,
            sampler=self.sampler,
            **refine_kwargs,
        )
        refined, spread = out.refined, None
        if self.pass_spread and out.spread is not None:
            spread = out.spread
        elif self.pass_spread:
            spread = self.diffusion.sample(
                polylines,
                element_mask,
                point_mask,
                num_samples=self.num_samples,
                num_steps=self.num_steps,
                sampler=self.sampler,
                **refine_kwargs,
            ).spread
        return RefinedPolylines(refined, spread)

    def forward(
        self,
        polylines: torch.Tensor,
        element_mask: torch.Tensor | None = None,
        point_mask: torch.Tensor | None = None,
        *encoder_args: Any,
        refine_kwargs: dict[str, Any] | None = None,
        **encoder_kwargs: Any,
    ) -> Any:
        """Refine, then call the encoder; returns the encoder's output.

        Args:
            polylines: online polylines (m).
            element_mask: True for valid elements.
            point_mask: True for valid points.
            encoder_args: further positional arguments of the encoder.
            refine_kwargs: keyword arguments of :meth:`refine` (e.g. ``element_class``).
            encoder_kwargs: further keyword arguments of the encoder.

        Shapes:
            polylines: ``(B, N, P, D)``; element_mask: ``(B, N)``; point_mask: ``(B, N, P)``.

        Raises:
            ValueError: ``spread_key`` is also among ``encoder_kwargs``.
        """
        out = self.refine(polylines, element_mask, point_mask, **(refine_kwargs or {}))
        x = out.polylines
        if out.spread is not None:
            if self.spread_as == "channel":
                x = torch.cat([x, out.spread[..., None]], dim=-1)
            else:
                if self.spread_key in encoder_kwargs:
                    raise ValueError(f"{self.spread_key!r} is passed by the refiner; do not pass it too")
                encoder_kwargs = {**encoder_kwargs, self.spread_key: out.spread}
        masks = (element_mask, point_mask) if self.pass_masks else ()
        return self.encoder(x, *masks, *encoder_args, **encoder_kwargs)

    def diffusion_loss(
        self,
        online: torch.Tensor,
        target: torch.Tensor,
        element_mask: torch.Tensor | None = None,
        point_mask: torch.Tensor | None = None,
        **loss_kwargs: Any,
    ) -> torch.Tensor:
        """The truncated-diffusion loss of the online polylines against the ground truth.

        Args:
            online: online polylines (m), as given to :meth:`forward`.
            target: ground-truth polylines (m), matched element for element and point for point.
            element_mask: True for valid elements.
            point_mask: True for valid points.
            loss_kwargs: ``cond``, ``cond_mask``, ``element_class`` or ``generator`` for
                :meth:`~mapdiffusion.MapDiffusion.loss`.

        Shapes:
            online, target: ``(B, N, P, D)``; element_mask: ``(B, N)``; point_mask: ``(B, N, P)``.

        Returns:
            A scalar tensor; add it to the host loss.
        """
        return self.diffusion.loss(online, target, element_mask, point_mask, **loss_kwargs)
