"""Tests of FourierEmbedding."""

from __future__ import annotations

import math

import pytest
import torch

from mapdiffusion.models.fourier_embedding import FourierEmbedding


def test_shapes_and_formula():
    torch.manual_seed(0)
    emb = FourierEmbedding(input_dim=2, hidden_dim=8, num_freq_bands=3)
    u = torch.randn(5, 2)
    cat = [torch.randn(5, 8), torch.randn(5, 8)]
    out = emb(continuous_inputs=u, categorical_embs=cat)
    assert out.shape == (5, 8)
    total = cat[0] + cat[1]
    for d in range(2):
        phase = u[:, d : d + 1] * emb.freqs.weight[d] * 2 * math.pi
        total = total + emb.mlps[d](torch.cat([phase.cos(), phase.sin(), u[:, d : d + 1]], -1))
    torch.testing.assert_close(out, emb.to_out(total))


def test_categorical_only_and_zero_input_dim():
    emb = FourierEmbedding(input_dim=0, hidden_dim=8, num_freq_bands=3)
    assert emb.freqs is None and len(emb.mlps) == 0
    cat = [torch.randn(4, 8)]
    torch.testing.assert_close(emb(categorical_embs=cat), emb.to_out(cat[0]))
    assert emb(categorical_embs=[torch.zeros(0, 8)]).shape == (0, 8)


def test_errors():
    emb = FourierEmbedding(input_dim=2, hidden_dim=8, num_freq_bands=3)
    with pytest.raises(ValueError, match="cannot both be None"):
        emb()
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        emb(continuous_inputs=torch.randn(4, 3))
    with pytest.raises(ValueError, match="input_dim >= 0"):
        FourierEmbedding(-1, 8, 3)


def test_state_dict_layout_matches_upstream_names():
    keys = set(FourierEmbedding(1, 8, 3).state_dict())
    assert keys == {
        "freqs.weight",
        "mlps.0.0.weight",
        "mlps.0.0.bias",
        "mlps.0.1.weight",
        "mlps.0.1.bias",
        "mlps.0.3.weight",
        "mlps.0.3.bias",
        "to_out.0.weight",
        "to_out.0.bias",
        "to_out.2.weight",
        "to_out.2.bias",
    }
