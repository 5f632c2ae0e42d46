"""QCNet's Fourier feature embedding of continuous descriptors plus categorical embeddings."""

from __future__ import annotations

import math

import torch
from einops import rearrange
from torch import nn

from mapdiffusion.models.weight_init import weight_init


class FourierEmbedding(nn.Module):
    r"""Embed ``D`` continuous scalars with learnable Fourier features, plus categorical embeddings.

    For each input dimension ``d`` with learnable frequencies :math:`\omega_{d,1..F}`
    (``freqs.weight[d]``),

    .. math::
        e_d = \mathrm{MLP}_d\big([\cos 2\pi\omega_d u_d,\ \sin 2\pi\omega_d u_d,\ u_d]\big),
        \qquad y = \mathrm{to\_out}\Big(\sum_d e_d + \sum_k c_k\Big),

    where :math:`c_k` are the given categorical embeddings. With ``input_dim == 0`` only the
    categorical sum goes through ``to_out``. Submodule names and layouts (``freqs``, ``mlps``,
    ``to_out``) match upstream QCNet's ``layers.FourierEmbedding``, so state dicts are
    interchangeable.

    Args:
        input_dim: number ``D`` of continuous scalars (may be 0).
        hidden_dim: output width ``H``.
        num_freq_bands: frequencies ``F`` per scalar.

    Raises:
        ValueError: a negative ``input_dim`` or non-positive sizes.
    """

    def __init__(self, input_dim: int, hidden_dim: int, num_freq_bands: int) -> None:
        super().__init__()
        if input_dim < 0 or hidden_dim < 1 or num_freq_bands < 1:
            raise ValueError(
                "FourierEmbedding needs input_dim >= 0, hidden_dim >= 1 and num_freq_bands >= 1, "
                f"got {input_dim}, {hidden_dim}, {num_freq_bands}"
            )
        self.input_dim = input_dim
        self.hidden_dim = hidden_dim
        self.freqs = nn.Embedding(input_dim, num_freq_bands) if input_dim != 0 else None
        self.mlps = nn.ModuleList(
            nn.Sequential(
                nn.Linear(num_freq_bands * 2 + 1, hidden_dim),
                nn.LayerNorm(hidden_dim),
                nn.ReLU(),
                nn.Linear(hidden_dim, hidden_dim),
            )
            for _ in range(input_dim)
        )
        self.to_out = nn.Sequential(nn.LayerNorm(hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim))
        self.apply(weight_init)

    def forward(
        self,
        continuous_inputs: torch.Tensor | None = None,
        categorical_embs: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Embed the inputs.

        Upstream calls this with keyword arguments only; a forward pre-hook that wants the
        descriptors must be registered with ``with_kwargs=True``.

        Args:
            continuous_inputs: the ``D`` scalars of every item (units of the descriptor: m, rad).
            categorical_embs: embeddings to add, each already of width ``H``.

        Shapes:
            continuous_inputs: ``(M, D)``; each categorical embedding ``(M, H)``.
            Returns ``(M, H)``.

        Returns:
            The embeddings.

        Raises:
            ValueError: both inputs are ``None``, or ``continuous_inputs`` is not ``(M, D)``.
        """
        if continuous_inputs is None:
            if categorical_embs is None:
                raise ValueError("continuous_inputs and categorical_embs cannot both be None")
            x = torch.stack(categorical_embs).sum(dim=0)
            return self.to_out(x)
        if (
            self.freqs is None
            or continuous_inputs.dim() != 2
            or (continuous_inputs.size(1) != self.input_dim)
        ):
            raise ValueError(
                f"continuous_inputs must have shape (M, {self.input_dim}), "
                f"got {tuple(continuous_inputs.shape)}"
            )
        u = rearrange(continuous_inputs, "m d -> m d 1")
        phase = u * self.freqs.weight * (2 * math.pi)  # (M, D, F)
        features = torch.cat([phase.cos(), phase.sin(), u], dim=-1)  # (M, D, 2F + 1)
        x = torch.stack([mlp(features[:, d]) for d, mlp in enumerate(self.mlps)]).sum(dim=0)
        if categorical_embs is not None:
            x = x + torch.stack(categorical_embs).sum(dim=0)
        return self.to_out(x)
