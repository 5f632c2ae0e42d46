"""Cheap paths that must compute what the plain ones compute.

* The U-Net cuts each group of elements to the length its valid points reach
  (:func:`~mapdiffusion.denoisers.unet1d.length_buckets`), so a whole QCNet map, where every
  polygon is padded to the longest, costs what its points cost. The output must equal the uncut
  forward's.
* Attention over one key (QCNet's pl2pl rows are sets of single vectors) skips the kernel: the
  softmax over one key is exactly 1.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from einops import rearrange

from mapdiffusion.denoisers import DenoiserConfig, build_denoiser, unet1d
from mapdiffusion.denoisers.layers import MaskedAttention
from mapdiffusion.denoisers.unet1d import length_buckets

LENGTHS = (3, 10, 0, 40, 2, 200, 17, 9)
"""Valid points per element: most short, one long, one element empty."""


def whole_map(lengths=LENGTHS, p=256, d=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    lengths = torch.tensor(lengths)
    x = torch.randn(1, len(lengths), p, d, generator=gen)
    point_mask = (torch.arange(p) < lengths[:, None])[None]
    return x, lengths[None] > 0, point_mask


def moved_off_identity(config: DenoiserConfig, seed=1):
    torch.manual_seed(seed)
    model = build_denoiser(config)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape) * 0.1)
    return model.eval()


def uncut(monkeypatch):
    """Every row at the full length: the forward before length buckets."""
    monkeypatch.setattr(unet1d, "length_buckets", lambda valid, multiple: [(slice(None), valid.size(1))])


def test_buckets_cover_each_row_and_are_multiples(monkeypatch):
    monkeypatch.setattr(unet1d, "GROUP_COST", 0)  # every candidate length its own group
    valid = whole_map()[2].reshape(len(LENGTHS), -1)
    groups = length_buckets(valid, 4)
    assert len(groups) > 3
    rows = torch.cat([torch.as_tensor(idx).reshape(-1) for idx, _ in groups])
    assert sorted(rows.tolist()) == list(range(len(LENGTHS)))
    for idx, size in groups:
        assert size % 4 == 0 and size <= valid.size(1)
        reach = torch.tensor(LENGTHS)[idx]
        assert bool((reach <= size).all())
        # no row padded past twice its reach (an empty row rides with the shortest group)
        assert bool(((reach > size // 2) | (size == 4) | (reach == 0)).all())


def test_groups_merge_where_a_group_costs_more_than_the_padding():
    valid = whole_map()[2].reshape(len(LENGTHS), -1)
    assert length_buckets(valid, 4) == [(slice(None), 256)]  # 8 rows: padding them is cheaper
    many = torch.zeros(400, 256, dtype=torch.bool)
    many[:399, :10] = True  # most polygons short, one long: the long one alone
    many[399] = True
    groups = length_buckets(many, 2)
    assert [(len(idx), size) for idx, size in groups] == [(399, 16), (1, 256)]


def test_one_group_when_every_row_reaches_alike():
    valid = torch.ones(5, 20, dtype=torch.bool)
    valid[2] = False  # an empty row changes nothing
    assert length_buckets(valid, 4) == [(slice(None), 20)]
    short = torch.zeros(5, 64, dtype=torch.bool)
    short[:, :5] = True
    assert length_buckets(short, 2) == [(slice(None), 8)]  # cut, but one group, no copy
    assert length_buckets(torch.zeros(3, 8, dtype=torch.bool), 2) == [(slice(None), 2)]


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"channel_mult": (1, 2, 4), "depth": 2},
        {"neighbours": 3, "num_classes": 3},
        {"cond_dim": 8},
    ],
    ids=["plain", "three-levels", "neighbours", "cond"],
)
def test_length_buckets_give_the_uncut_output(monkeypatch, kw):
    monkeypatch.setattr(unet1d, "GROUP_COST", 0)
    config = DenoiserConfig(kind="unet1d", latent_dim=2, hidden_dim=16, num_heads=2, **kw)
    model = moved_off_identity(config)
    x, element_mask, point_mask = whole_map()
    extra = {}
    if kw.get("num_classes"):
        extra["element_class"] = torch.tensor([[0, 1, 2, 0, 1, 2, 0, 1]])
    if kw.get("cond_dim"):
        extra["cond"] = torch.randn(1, 3, 8)
    t = torch.tensor([5])
    x.requires_grad_(True)
    cut = model(x, t, element_mask, point_mask, **extra)
    (grad_cut,) = torch.autograd.grad(cut.square().sum(), x)
    uncut(monkeypatch)
    full = model(x, t, element_mask, point_mask, **extra)
    (grad_full,) = torch.autograd.grad(full.square().sum(), x)
    assert full.abs().max() > 1e-2  # a real output, not the identity's zero
    torch.testing.assert_close(cut, full, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grad_cut, grad_full, atol=1e-5, rtol=1e-4)


def test_a_cut_too_short_would_change_the_output(monkeypatch):
    """The test above can fail: cutting a row shorter than its valid points changes the result."""
    model = moved_off_identity(DenoiserConfig(kind="unet1d", latent_dim=2, hidden_dim=16, num_heads=2))
    x, element_mask, point_mask = whole_map()
    t = torch.tensor([5])
    with torch.no_grad():
        right = model(x, t, element_mask, point_mask)
        monkeypatch.setattr(unet1d, "length_buckets", lambda valid, multiple: [(slice(None), 64)])
        wrong = model(x, t, element_mask, point_mask)
    assert not torch.allclose(right, wrong, atol=1e-3)


def reference_attention(attn: MaskedAttention, query, context, key_mask):
    h = attn.num_heads
    q = rearrange(attn.q(query), "g l (h c) -> g h l c", h=h)
    k, v = rearrange(attn.kv(context), "g l (two h c) -> two g h l c", two=2, h=h)
    any_valid = key_mask.any(-1)
    safe = key_mask | ~any_valid[:, None]
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=safe[:, None, None, :])
    out = attn.out(rearrange(out, "g h l c -> g l (h c)"))
    return out * any_valid[:, None, None].to(out.dtype)


@pytest.mark.parametrize("kv_dim", [None, 8])
def test_one_key_attention_equals_the_softmax_over_it(kv_dim):
    torch.manual_seed(0)
    attn = MaskedAttention(16, 2, kv_dim=kv_dim)
    query = torch.randn(40, 3, 16)
    context = torch.randn(40, 1, kv_dim or 16)
    key_mask = torch.rand(40, 1) > 0.3
    with torch.no_grad():
        assert torch.equal(
            attn(query, context, key_mask), reference_attention(attn, query, context, key_mask)
        )
    attn(query, context, key_mask).square().sum().backward()
    for name, p in attn.named_parameters():  # q stays in the graph (DDP sees it used); its gradient is 0
        assert p.grad is not None, name
    assert float(attn.q.weight.grad.abs().max()) == 0.0
    assert float(attn.kv.weight.grad.abs().max()) > 0.0


@pytest.mark.parametrize("start", ["deterministic", "noised"])
@pytest.mark.parametrize("num_steps", [1, 3])
def test_a_sparse_map_is_refined_on_its_valid_points_with_the_same_numbers(monkeypatch, start, num_steps):
    from mapdiffusion import MapDiffusion, MapDiffusionConfig, polar
    from mapdiffusion import sparse as md

    torch.manual_seed(0)
    model = MapDiffusion(
        MapDiffusionConfig(
            codec=polar(20.0),
            denoiser=DenoiserConfig(kind="unet1d", hidden_dim=16, num_heads=2),
            t_trunc=8,
        )
    )
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape) * 0.05)
    x, element_mask, point_mask = whole_map(d=3)
    x = x * torch.tensor([10.0, 1.0, 1.0])
    x[~point_mask] = float("nan")  # what sits in padded slots is never read, and comes back as given
    assert point_mask.float().mean() < md.SPARSE_FILL  # the sparse path

    def refine():
        out = model.refine(
            x,
            element_mask,
            point_mask,
            num_steps=num_steps,
            start=start,
            generator=torch.Generator().manual_seed(5),
        )
        return out.refined

    with torch.no_grad():
        sparse = refine()
        monkeypatch.setattr(md, "SPARSE_FILL", 0.0)  # every map padded
        padded = refine()
    assert torch.equal(sparse[point_mask], padded[point_mask])
    assert torch.isnan(sparse[~point_mask]).all() and torch.isnan(padded[~point_mask]).all()
    assert (sparse[point_mask] - x[point_mask]).abs().max() > 1e-3  # it did refine
