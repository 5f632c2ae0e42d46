"""The forward contract every denoiser core follows, and its configuration."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from mapdiffusion._validation import check_condition, check_context, check_finite, check_tensor, resolve_masks
from mapdiffusion.denoisers.neighbours import NeighbourGeometry


@dataclass(frozen=True)
class DenoiserConfig:
    """Configuration of a denoiser core; JSON-serialisable and saved with the weights.

    Args:
        kind: ``"unet1d"`` or ``"transformer"``.
        latent_dim: ``D`` of the samples it denoises (the codec's latent size); ``None`` lets
            :class:`~mapdiffusion.MapDiffusionConfig` fill it in from its codec.
        hidden_dim: width of the point features.
        depth: Transformer blocks, or residual blocks per U-Net level.
        num_heads: attention heads (across elements, along points, to condition tokens).
        cond_dim: width ``C`` of the condition tokens; 0 builds no condition path.
        num_classes: number of element classes embedded (0: no class input).
        channel_mult: U-Net width multipliers per level; ``len`` is the number of levels.
        dropout: dropout rate inside the blocks.
        neighbours: ``k`` of the neighbour-geometry layer
            (:class:`~mapdiffusion.denoisers.neighbours.NeighbourGeometry`): every point reads its
            ``k`` nearest points on other elements in its own frame. 0 builds no such layer. It
            takes the first two latent dims as positions (a Cartesian latent).
        neighbour_scale: the length (latent units) that maps to 1 in the neighbour descriptor.
        neighbour_ends: the neighbour layer also reads each point's nearest endpoints of other
            elements, this many (needs ``neighbours >= 1``).
        context_polylines: the neighbour layer also reads context polylines given to ``forward``
            (e.g. the tracks of the agents observed in the scene, encoded like the map).
        set_inducing: the Transformer's attention across elements: 0 attends over every element
            (cost ``N²`` per row); ``m > 0`` attends through ``m`` learned inducing tokens (Set
            Transformer's ISAB: the tokens read the elements, the elements read the tokens; cost
            ``2·N·m``), still permutation-equivariant.
    """

    kind: str = "transformer"
    latent_dim: int | None = None
    hidden_dim: int = 64
    depth: int = 2
    num_heads: int = 4
    cond_dim: int = 0
    num_classes: int = 0
    channel_mult: tuple[int, ...] = field(default=(1, 2))
    dropout: float = 0.0
    neighbours: int = 0
    neighbour_scale: float = 0.1
    neighbour_ends: int = 0
    context_polylines: bool = False
    set_inducing: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "channel_mult", tuple(int(c) for c in self.channel_mult))
        if self.kind not in ("unet1d", "transformer"):
            raise ValueError(f"kind must be 'unet1d' or 'transformer', got {self.kind!r}")
        for name in ("latent_dim", "hidden_dim", "depth", "num_heads"):
            if name == "latent_dim" and self.latent_dim is None:
                continue
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.neighbours < 0:
            raise ValueError(f"neighbours must be >= 0, got {self.neighbours}")
        if not self.neighbour_scale > 0:
            raise ValueError(f"neighbour_scale must be > 0, got {self.neighbour_scale}")
        if self.set_inducing < 0 or self.set_inducing == 1:
            raise ValueError(
                f"set_inducing must be 0 or >= 2, got {self.set_inducing} (with one token the "
                "elements' queries go unused: a softmax over one key is 1)"
            )
        if self.set_inducing and self.kind != "transformer":
            raise ValueError(f"set_inducing applies to the transformer core, got kind={self.kind!r}")
        if self.neighbour_ends < 0:
            raise ValueError(f"neighbour_ends must be >= 0, got {self.neighbour_ends}")
        if self.neighbour_ends and not self.neighbours:
            raise ValueError("neighbour_ends needs neighbours >= 1 (the layer that reads them)")
        if self.context_polylines and not self.neighbours:
            raise ValueError("context_polylines needs neighbours >= 1 (the layer that reads them)")
        if self.neighbours and self.latent_dim is not None and self.latent_dim < 2:
            raise ValueError(
                f"neighbours needs latent_dim >= 2 (positions), got latent_dim={self.latent_dim}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


class Denoiser(nn.Module):
    """Base class: checks the inputs, then calls the core's ``_forward``.

    A core predicts a *residual* that :class:`~mapdiffusion.MapDiffusion` adds to the identity
    prediction, and its output layer starts at zero, so a freshly built refiner returns its input.

    Shapes:
        sample ``(B, N, P, D)``, timestep ``(B,)`` int, element_mask ``(B, N)`` bool, point_mask
        ``(B, N, P)`` bool, cond ``(B, M, C)``, cond_mask ``(B, M)`` bool, element_class ``(B, N)``
        int, context_polylines ``(B, M, S, D)``, context_mask ``(B, M, S)`` → ``(B, N, P, D)``.
        Invalid points of the output are zero.
    """

    def __init__(self, config: DenoiserConfig) -> None:
        super().__init__()
        if config.latent_dim is None:
            raise ValueError("DenoiserConfig.latent_dim must be set to build a denoiser on its own")
        self.config = config

    def _neighbour_layer(self, dim: int) -> NeighbourGeometry | None:
        c = self.config
        if not c.neighbours:
            return None
        return NeighbourGeometry(
            dim,
            c.num_heads,
            c.neighbours,
            c.neighbour_scale,
            c.num_classes,
            context=c.context_polylines,
            ends=c.neighbour_ends,
        )

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor,
        element_mask: torch.Tensor | None = None,
        point_mask: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
        element_class: torch.Tensor | None = None,
        context_polylines: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        check_tensor("sample", sample, 4, f"(B, N, P, D={self.config.latent_dim})")
        inputs = self._inputs(
            sample,
            timestep,
            element_mask,
            point_mask,
            cond,
            cond_mask,
            element_class,
            context_polylines,
            context_mask,
        )
        point_mask = inputs[2]
        check_finite("sample", sample, point_mask)
        if sample.shape[1] == 0:
            return self._nothing_to_denoise(sample)
        x = sample.masked_fill(~point_mask[..., None], 0.0)
        out = self._forward(x, *inputs)
        return out.masked_fill(~point_mask[..., None], 0.0)

    def forward_valid(
        self,
        values: torch.Tensor,
        slot: torch.Tensor,
        timestep: torch.Tensor,
        element_mask: torch.Tensor,
        point_mask: torch.Tensor,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
        element_class: torch.Tensor | None = None,
        context_polylines: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`forward` on the valid points of a padded map, given as those points alone.

        ``values`` are the rows of a ``(B, N, P, D)`` sample at its valid points, ``slot`` their
        flat indices in ``B·N·P`` (``point_mask.reshape(-1).nonzero()``, in that order). Returns
        ``forward(sample).reshape(-1, D)[slot]``. Cores that can skip the padded layout do (the
        U-Net packs the points directly, :meth:`_forward_valid`); a mostly padded map, such as a
        whole QCNet map, then costs what its points cost.

        Shapes:
            values ``(S, D)``, slot ``(S,)`` int, point_mask ``(B, N, P)`` (the rest as in
            :meth:`forward`) → ``(S, D)``.
        """
        d = self.config.latent_dim
        check_tensor("values", values, 2, f"(S, D={d})")
        if values.size(-1) != d:
            raise ValueError(f"values must have shape (S, D={d}), got {tuple(values.shape)}")
        b, n, p = point_mask.shape
        shape = values.new_zeros(()).expand(b, n, p, values.size(-1))  # shape, dtype, device; no memory
        inputs = self._inputs(
            shape,
            timestep,
            element_mask,
            point_mask,
            cond,
            cond_mask,
            element_class,
            context_polylines,
            context_mask,
        )
        if slot.shape != (values.size(0),) or int(inputs[2].sum()) != values.size(0):
            raise ValueError(
                f"values must hold one row per valid point of point_mask ({int(inputs[2].sum())}), with "
                f"slot their flat indices; got values {tuple(values.shape)} and slot {tuple(slot.shape)}"
            )
        check_finite("values", values)
        if n == 0 or values.size(0) == 0:
            return self._nothing_to_denoise(values)
        return self._forward_valid(values, slot, *inputs)

    def _nothing_to_denoise(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` unchanged, with a (zero) path to the weights so that ``backward()`` works."""
        return x.clone() + 0.0 * sum(p.reshape(-1)[0] for p in self.parameters())

    def _forward_valid(
        self, values, slot, t, element_mask, point_mask, cond, cond_mask, element_class, context
    ):
        """The padded map, :meth:`_forward`, its valid points (cores override this to skip the padding)."""
        b, n, p = point_mask.shape
        padded = values.new_zeros(b * n * p, values.size(-1)).index_copy(0, slot, values).view(b, n, p, -1)
        out = self._forward(padded, t, element_mask, point_mask, cond, cond_mask, element_class, context)
        return out.reshape(-1, values.size(-1))[slot]

    def _inputs(
        self,
        sample,
        timestep,
        element_mask,
        point_mask,
        cond,
        cond_mask,
        element_class,
        context_polylines,
        context_mask,
    ):
        """Every input but the sample's values checked (``sample`` gives the shape, dtype and
        device): ``(timestep, element_mask, point_mask, cond, cond_mask, element_class, context)``."""
        d = self.config.latent_dim
        b, n, p, dim = sample.shape
        if dim != d:
            raise ValueError(f"sample must have shape (B, N, P, D={d}), got D={dim}")
        if p < 1:
            raise ValueError(f"sample must have P >= 1 points per element, got P={p}")
        if not isinstance(timestep, torch.Tensor) or timestep.shape != (b,) or timestep.is_floating_point():
            raise ValueError(
                f"timestep must be an integer tensor of shape (B={b},), got {getattr(timestep, 'shape', timestep)}"
            )
        element_mask, point_mask = resolve_masks(sample, element_mask, point_mask)
        cond, cond_mask = check_condition(cond, cond_mask, b, self.config.cond_dim, sample)
        if element_class is not None:
            if self.config.num_classes == 0:
                raise ValueError("element_class was given but this denoiser was built with num_classes=0")
            if element_class.shape != (b, n) or element_class.is_floating_point():
                raise ValueError(
                    f"element_class must be an integer tensor of shape (B, N) = {(b, n)}, got {tuple(element_class.shape)}"
                )
            valid_cls = element_class[element_mask]
            if valid_cls.numel() and (
                int(valid_cls.min()) < 0 or int(valid_cls.max()) >= self.config.num_classes
            ):
                raise ValueError(f"element_class values must lie in [0, {self.config.num_classes})")
            element_class = element_class.clamp(0, self.config.num_classes - 1)
        context_polylines, context_mask = self._check_context(context_polylines, context_mask, sample)
        weight = next(self.parameters())
        if sample.dtype != weight.dtype:
            raise TypeError(f"sample has dtype {sample.dtype} but the denoiser's weights are {weight.dtype}")
        context = None if context_polylines is None else (context_polylines, context_mask)
        return timestep, element_mask, point_mask, cond, cond_mask, element_class, context

    def _check_context(self, context, context_mask, sample):
        if context is not None and not self.config.context_polylines:
            raise ValueError(
                "context_polylines was given but this denoiser was built with context_polylines=False"
            )
        context, context_mask = check_context(context, context_mask, sample.shape[0], self.config.latent_dim)
        if context is not None and context.dtype != sample.dtype:
            raise TypeError(f"context_polylines is {context.dtype} but sample is {sample.dtype}")
        return (None, None) if context is None else (context[..., :2], context_mask)

    def _forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        element_mask: torch.Tensor,
        point_mask: torch.Tensor,
        cond: torch.Tensor | None,
        cond_mask: torch.Tensor | None,
        element_class: torch.Tensor | None,
        context: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        raise NotImplementedError
