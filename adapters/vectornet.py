"""Refine a VectorNet's map vectors with map diffusion before its polyline subgraph.

:class:`VectorNetRefiner` wraps the host module instance (composition; the host is not copied
or changed): it reads the map vector rows from the host's call by the argument names of a
:class:`VectorSchema`, lays them out as a padded map ``(B, N, P, D)`` (``N`` map polylines per
scene, ``P`` vectors per polyline, see :mod:`mapdiffusion.models.vectornet_layout`), refines them
with a :class:`~mapdiffusion.MapDiffusion` whose codec denoises the four coordinates and carries
the attributes and the polyline id, puts the rows back in their original order and calls the
host with them. Everything else of the call passes through unchanged. The diffusion model sees
the vectors in the frame the host is given (the online map's ego frame); the host's own
normalisation happens afterwards, inside it.

A freshly built refiner is the identity, so the wrapped host's output equals the host's own bit
for bit; refinement keeps the autograd graph, so a host loss trains the denoiser too.

Wrapping a host, for :class:`~mapdiffusion.models.vectornet_predictor.VectorNetPredictor`::

    from mapdiffusion import MapDiffusion
    from mapdiffusion.adapters.vectornet import PREDICTOR, VectorNetRefiner, diffusion_config

    diffusion = MapDiffusion(diffusion_config(num_attributes=A))   # rows are 4 + A + 1 wide
    model = VectorNetRefiner(predictor, diffusion, schema=PREDICTOR)
    out = model(map_vectors, map_index, map_batch, agent_vectors, ...)   # the host's own call
    loss = host_loss(out) + model.diffusion_loss(
        map_vectors, map_index, map_batch, agent_vectors, ..., target_vectors=gt_map_vectors
    )
"""

from __future__ import annotations

import copy
import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from mapdiffusion.codecs import vectornet
from mapdiffusion.config import MapDiffusionConfig
from mapdiffusion.diffusion import MapDiffusion
from mapdiffusion.models.vectornet_layout import VectorLayout, vector_layout


@dataclass(frozen=True)
class VectorSchema:
    """Where the host's forward receives the map vectors.

    Args:
        vectors: name of the argument holding the map vector rows ``(V, D)``:
            ``[x_s, y_s, x_e, y_e, attributes..., polyline_id]`` (m).
        polyline_index: name of the argument holding the polyline of every row ``(V,)``.
        polyline_batch: name of the argument holding the scene of every polyline ``(L,)``.
        container: when set, the three names are attributes (or mapping keys) of this argument,
            e.g. a torch_geometric ``Data``/``Batch`` or a dict; the host then receives a shallow
            copy of it with the refined vectors.
    """

    vectors: str = "vectors"
    polyline_index: str = "polyline_index"
    polyline_batch: str = "polyline_batch"
    container: str | None = None


#: the arguments of :class:`mapdiffusion.models.vectornet.VectorNet`.
VECTORNET = VectorSchema()
#: the map arguments of :class:`mapdiffusion.models.vectornet_predictor.VectorNetPredictor`.
PREDICTOR = VectorSchema("map_vectors", "map_polyline_index", "map_polyline_batch")


def diffusion_config(
    num_attributes: int, scale: tuple[float, float] = (30.0, 15.0), **kwargs: Any
) -> MapDiffusionConfig:
    """A :class:`~mapdiffusion.MapDiffusionConfig` for vector rows with ``num_attributes`` attributes.

    The codec is ``vectornet(num_attributes + 1, scale)``: the four coordinates (m) are denoised,
    the attributes and the trailing polyline id are carried unchanged.

    Args:
        num_attributes: attribute columns between the coordinates and the polyline id.
        scale: ``(x, y)`` lengths (m) mapped to 1 in the latent.
        kwargs: other :class:`~mapdiffusion.MapDiffusionConfig` fields.
    """
    return MapDiffusionConfig(codec=vectornet(num_attributes + 1, scale), **kwargs)


def _check_codec(diffusion: MapDiffusion) -> None:
    codec = diffusion.codec
    carried = tuple(range(4, codec.input_dim))
    if codec.linear_dims != (0, 1, 2, 3) or codec.carry_dims != carried:
        raise ValueError(
            "diffusion must use a vectornet codec that denoises channels 0-3 and carries the rest "
            "(attributes and polyline id), e.g. diffusion_config(num_attributes); got linear "
            f"{codec.linear_dims}, carried {codec.carry_dims}, angles {codec.angle_dims}"
        )


def vector_diffusion_loss(
    diffusion: MapDiffusion,
    online_vectors: torch.Tensor,
    target_vectors: torch.Tensor,
    polyline_index: torch.Tensor,
    polyline_batch: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """The map-diffusion loss of online map vectors against ground-truth vectors, row by row.

    Args:
        diffusion: the refiner's diffusion model.
        online_vectors: the online map's vector rows (m), as the host receives them.
        target_vectors: ground-truth rows (m), aligned with ``online_vectors`` row for row.
        polyline_index: polyline of every row.
        polyline_batch: scene of every polyline.
        generator: random source of the diffusion noise and timesteps.

    Shapes:
        online_vectors, target_vectors: ``(V, D)``; polyline_index: ``(V,)``;
        polyline_batch: ``(L,)``.

    Returns:
        A scalar tensor (0, with a gradient path, when there are no rows).

    Raises:
        ValueError: ``target_vectors`` does not have the shape of ``online_vectors``.
    """
    if not isinstance(target_vectors, torch.Tensor) or target_vectors.shape != online_vectors.shape:
        raise ValueError(
            f"target_vectors must have the shape of the online map vectors {tuple(online_vectors.shape)} "
            f"(aligned row for row), got {tuple(getattr(target_vectors, 'shape', ()))}"
        )
    layout = vector_layout(polyline_index, polyline_batch, min_points=diffusion.config.min_points)
    online = layout.to_dense(online_vectors)
    target = layout.to_dense(target_vectors)
    return diffusion.loss(online, target, layout.element_mask, layout.point_mask, generator=generator)


class VectorNetRefiner(nn.Module):
    """A VectorNet-style host whose map vectors are refined by map diffusion on every call.

    Call it exactly as the host; it returns the host's output.

    Args:
        host: the host module instance (e.g. a
            :class:`~mapdiffusion.models.vectornet.VectorNet`); used as is, never copied.
        diffusion: a :class:`~mapdiffusion.MapDiffusion` with a vectornet codec for the host's
            row width (see :func:`diffusion_config`).
        schema: where the host's forward receives the map vectors.
        num_steps: denoising steps of :meth:`~mapdiffusion.MapDiffusion.refine`.
        start: ``"deterministic"`` or ``"noised"`` (which draws from torch's global RNG).
        sampler: ``"ddim"`` or ``"ddpm"``.
        eta: DDIM stochasticity.

    Raises:
        TypeError: ``host`` or ``diffusion`` is not an ``nn.Module`` / ``MapDiffusion``.
        ValueError: the codec is not a vectornet codec, or the schema names no argument of the
            host's forward.
    """

    def __init__(
        self,
        host: nn.Module,
        diffusion: MapDiffusion,
        schema: VectorSchema = VECTORNET,
        num_steps: int = 1,
        start: str = "deterministic",
        sampler: str = "ddim",
        eta: float = 0.0,
    ) -> None:
        super().__init__()
        if not isinstance(host, nn.Module):
            raise TypeError(f"host must be an nn.Module instance, got {type(host).__name__}")
        if not isinstance(diffusion, MapDiffusion):
            raise TypeError(f"diffusion must be a MapDiffusion, got {type(diffusion).__name__}")
        _check_codec(diffusion)
        self.host = host
        self.diffusion = diffusion
        self.schema = schema
        self.num_steps = num_steps
        self.start = start
        self.sampler = sampler
        self.eta = eta
        self._signature = inspect.signature(host.forward)
        names = (
            [schema.container]
            if schema.container
            else [schema.vectors, schema.polyline_index, schema.polyline_batch]
        )
        params = self._signature.parameters
        takes_kwargs = any(p.kind is p.VAR_KEYWORD for p in params.values())
        missing = [n for n in names if n not in params and not takes_kwargs]
        if missing:
            raise ValueError(
                f"schema names {missing}, which {type(host).__name__}.forward does not take; "
                f"its arguments are {list(params)}"
            )

    # ------------------------------------------------------------------ host call plumbing
    def _bind(self, args: tuple, kwargs: dict) -> inspect.BoundArguments:
        try:
            return self._signature.bind(*args, **kwargs)
        except TypeError as error:
            raise TypeError(f"arguments do not fit {type(self.host).__name__}.forward: {error}") from None

    def _read(self, bound: inspect.BoundArguments) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s = self.schema
        names = (s.vectors, s.polyline_index, s.polyline_batch)
        if s.container is None:
            source, where = bound.arguments, "argument"
            get = lambda name: source[name]  # noqa: E731
        else:
            if s.container not in bound.arguments:
                raise ValueError(f"the host call has no argument {s.container!r} (schema.container)")
            source, where = bound.arguments[s.container], f"field of {s.container!r}"
            if isinstance(source, Mapping):
                get = lambda name: source[name]  # noqa: E731
            else:
                get = lambda name: getattr(source, name)  # noqa: E731
        values = []
        for name in names:
            try:
                values.append(get(name))
            except (KeyError, AttributeError):
                raise ValueError(f"the host call has no {where} {name!r} named by the schema") from None
        return values[0], values[1], values[2]

    def _write(self, bound: inspect.BoundArguments, vectors: torch.Tensor) -> None:
        s = self.schema
        if s.container is None:
            bound.arguments[s.vectors] = vectors
            return
        source = bound.arguments[s.container]
        if isinstance(source, Mapping):
            replaced = dict(source)
            replaced[s.vectors] = vectors
        else:
            replaced = copy.copy(source)
            setattr(replaced, s.vectors, vectors)
        bound.arguments[s.container] = replaced

    # ------------------------------------------------------------------ public API
    def layout(self, polyline_index: torch.Tensor, polyline_batch: torch.Tensor) -> VectorLayout:
        """The padded ``(B, N, P)`` layout the diffusion model sees (``P >= min_points``)."""
        return vector_layout(polyline_index, polyline_batch, min_points=self.diffusion.config.min_points)

    def refine_vectors(
        self, vectors: torch.Tensor, polyline_index: torch.Tensor, polyline_batch: torch.Tensor
    ) -> torch.Tensor:
        """Refined map vector rows, in the input's row order; attributes and ids unchanged.

        Shapes:
            vectors: ``(V, D)``; polyline_index: ``(V,)``; polyline_batch: ``(L,)``.
            Returns ``(V, D)``.

        Raises:
            ValueError: ``vectors`` is not ``(V, D)`` with the codec's ``D``, or a bad index.
        """
        d = self.diffusion.codec.input_dim
        if not isinstance(vectors, torch.Tensor) or vectors.dim() != 2 or vectors.shape[1] != d:
            raise ValueError(
                f"map vectors must have shape (V, D={d}) for this refiner's codec, "
                f"got {tuple(getattr(vectors, 'shape', ()))}"
            )
        layout = self.layout(polyline_index, polyline_batch)
        if layout.num_rows == 0:
            return vectors
        refined = self.diffusion.refine(
            layout.to_dense(vectors),
            layout.element_mask,
            layout.point_mask,
            num_steps=self.num_steps,
            start=self.start,
            sampler=self.sampler,
            eta=self.eta,
        ).refined
        return layout.to_rows(refined)

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        """Refine the map vectors of the host call, then make it; returns the host's output."""
        bound = self._bind(args, kwargs)
        vectors, polyline_index, polyline_batch = self._read(bound)
        self._write(bound, self.refine_vectors(vectors, polyline_index, polyline_batch))
        return self.host(*bound.args, **bound.kwargs)

    def diffusion_loss(
        self,
        *args: Any,
        target_vectors: torch.Tensor,
        generator: torch.Generator | None = None,
        **kwargs: Any,
    ) -> torch.Tensor:
        """The diffusion loss for a host call: pass the host's arguments and the ground truth.

        Args:
            args, kwargs: the host call, exactly as for :meth:`forward` (its map vectors are the
                online map).
            target_vectors: ground-truth map vector rows ``(V, D)`` (m), aligned row for row with
                the host call's map vectors.
            generator: random source of the diffusion noise and timesteps.

        Returns:
            A scalar tensor; add it to the host loss.
        """
        vectors, polyline_index, polyline_batch = self._read(self._bind(args, kwargs))
        return vector_diffusion_loss(
            self.diffusion, vectors, target_vectors, polyline_index, polyline_batch, generator
        )
