"""Tests of AttentionLayer against a per-node loop written from the equations."""

from __future__ import annotations

import pytest
import torch

from mapdiffusion.models.attention_layer import AttentionLayer


def loop_reference(layer, x, r, edge_index):
    """The layer's equations, one target node at a time (dropout off)."""
    if isinstance(x, tuple):
        xs, xd, res = layer.attn_prenorm_x_src(x[0]), layer.attn_prenorm_x_dst(x[1]), x[1]
    else:
        xs = xd = layer.attn_prenorm_x_src(x)
        res = x
    rn = layer.attn_prenorm_r(r)
    h, d = layer.num_heads, layer.head_dim
    rows = []
    for i in range(xd.size(0)):
        edges = (edge_index[1] == i).nonzero().flatten()
        q = layer.to_q(xd[i]).view(h, d)
        m = torch.zeros(h, d)
        if len(edges):
            j = edge_index[0, edges]
            k = (layer.to_k(xs[j]) + layer.to_k_r(rn[edges])).view(-1, h, d)
            v = (layer.to_v(xs[j]) + layer.to_v_r(rn[edges])).view(-1, h, d)
            alpha = torch.softmax((k * q).sum(-1) * d**-0.5, dim=0)  # (E_i, h)
            m = (alpha.unsqueeze(-1) * v).sum(0)
        m = m.reshape(-1)
        g = torch.sigmoid(layer.to_g(torch.cat([m, xd[i]])))
        rows.append(layer.to_out(m + g * (layer.to_s(xd[i]) - m)))
    out = res + layer.attn_postnorm(torch.stack(rows))
    return out + layer.ff_postnorm(layer.ff_mlp(layer.ff_prenorm(out)))


@pytest.mark.parametrize("bipartite", [True, False])
def test_matches_loop_reference(bipartite):
    torch.manual_seed(0)
    layer = AttentionLayer(16, 2, 4, 0.0, bipartite=bipartite, has_pos_emb=True)
    n_src, n_dst = (7, 4) if bipartite else (6, 6)
    edge_index = torch.stack([torch.randint(0, n_src, (15,)), torch.randint(0, n_dst - 1, (15,))])
    r = torch.randn(15, 16)
    x = (torch.randn(n_src, 16), torch.randn(n_dst, 16)) if bipartite else torch.randn(n_src, 16)
    out = layer(x, r, edge_index)
    assert out.shape == (n_dst, 16)  # the last target has no incoming edge
    torch.testing.assert_close(out, loop_reference(layer, x, r, edge_index))


def test_self_layer_shares_prenorm_and_bipartite_does_not():
    self_layer = AttentionLayer(8, 2, 4, 0.0, False, True)
    bi_layer = AttentionLayer(8, 2, 4, 0.0, True, True)
    assert self_layer.attn_prenorm_x_dst is self_layer.attn_prenorm_x_src
    assert bi_layer.attn_prenorm_x_dst is not bi_layer.attn_prenorm_x_src


def test_empty_graph_and_bad_r():
    layer = AttentionLayer(8, 2, 4, 0.0, True, True)
    out = layer(
        (torch.zeros(0, 8), torch.randn(3, 8)),
        torch.zeros(0, 8),
        torch.zeros(2, 0, dtype=torch.long),
    )
    assert out.shape == (3, 8) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="r must have shape"):
        layer(
            (torch.randn(2, 8), torch.randn(3, 8)),
            torch.zeros(4, 8),
            torch.zeros(2, 1, dtype=torch.long),
        )


def test_upstream_attribute_names():
    names = {n for n, _ in AttentionLayer(8, 2, 4, 0.1, True, True).named_children()}
    assert names == {
        "to_q",
        "to_k",
        "to_v",
        "to_k_r",
        "to_v_r",
        "to_s",
        "to_g",
        "to_out",
        "attn_drop",
        "ff_mlp",
        "attn_prenorm_x_src",
        "attn_prenorm_x_dst",
        "attn_prenorm_r",
        "attn_postnorm",
        "ff_prenorm",
        "ff_postnorm",
    }
    assert AttentionLayer(8, 2, 4, 0.1, True, True).to_k.bias is None
