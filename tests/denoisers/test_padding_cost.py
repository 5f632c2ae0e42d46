"""Cheap paths that must compute what the plain ones compute.

* The U-Net packs mostly padded rows end to end, each cut to the length its valid points reach
  (:class:`~mapdiffusion.denoisers.unet1d.PackedRows`), so a whole QCNet map, where every polygon
  is padded to the longest, costs what its points cost. The output must equal the padded forward's.
* Attention over one key (QCNet's pl2pl rows are sets of single vectors) skips the kernel: the
  softmax over one key is exactly 1.
* The Transformer groups many rows by how far their valid elements and points reach and cuts each
  group to its reach (:func:`~mapdiffusion.denoisers.transformer.row_buckets`): a whole map's
  pl2pl sets then attend over far fewer padded keys. The output must equal the one-pass forward's.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from einops import rearrange

from mapdiffusion.denoisers import DenoiserConfig, build_denoiser, transformer, unet1d
from mapdiffusion.denoisers.layers import MaskedAttention
from mapdiffusion.denoisers.unet1d import PackedRows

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


def test_packing_cuts_each_row_to_a_multiple_with_a_gap_after_it():
    valid = whole_map()[2].reshape(len(LENGTHS), -1)
    packed = PackedRows(valid, 4)
    cuts = [-(-n // 4) * 4 for n in LENGTHS]
    assert packed.total == sum(c + 4 for c in cuts if c)  # an empty row takes no sample
    assert torch.bincount(packed.rows, minlength=len(LENGTHS)).tolist() == cuts
    assert packed.sample_row.numel() == packed.total
    starts = packed.pos[packed.cols == 0]
    assert bool((starts % 4 == 0).all())  # aligned for every stride-2 level
    x = torch.randn(len(LENGTHS), 3, 256) * valid[:, None]
    y = packed.pack(x)
    assert y.shape == (1, 3, packed.total)
    assert torch.equal(packed.unpack(y, 256), x)  # nothing valid lost, nothing else kept
    gaps = torch.ones(packed.total, dtype=torch.bool)
    gaps[packed.pos] = False
    assert int(gaps.sum()) == 4 * sum(1 for c in cuts if c) and float(y[0][:, gaps].abs().max()) == 0.0


def test_dense_rows_keep_the_padded_layout():
    assert PackedRows.of(torch.ones(5, 20, dtype=torch.bool), 4) is None
    assert PackedRows.of(torch.zeros(3, 8, dtype=torch.bool), 2) is None  # nothing valid
    assert PackedRows.of(whole_map()[2].reshape(len(LENGTHS), -1), 4) is not None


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
def test_packed_rows_give_the_padded_output(monkeypatch, kw):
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
    calls = []
    original = PackedRows.of
    monkeypatch.setattr(PackedRows, "of", classmethod(lambda cls, *a: calls.append(1) or original(*a)))
    cut = model(x, t, element_mask, point_mask, **extra)
    (grad_cut,) = torch.autograd.grad(cut.square().sum(), x)
    assert calls  # the packed path ran
    monkeypatch.setattr(unet1d, "PACK_FILL", 0.0)  # never packed
    full = model(x, t, element_mask, point_mask, **extra)
    (grad_full,) = torch.autograd.grad(full.square().sum(), x)
    assert full.abs().max() > 1e-2  # a real output, not the identity's zero
    torch.testing.assert_close(cut, full, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grad_cut, grad_full, atol=1e-5, rtol=1e-4)


def test_rows_packed_without_a_gap_would_change_the_output(monkeypatch):
    """The test above can fail: rows laid end to end with no gap between them leak into each other."""
    model = moved_off_identity(DenoiserConfig(kind="unet1d", latent_dim=2, hidden_dim=16, num_heads=2))
    x, element_mask, point_mask = whole_map(lengths=(4, 8, 6, 2, 10, 200))
    t = torch.tensor([5])
    init = PackedRows.__init__

    def no_gap(self, valid, multiple):
        init(self, valid, multiple)
        cut = torch.bincount(self.rows, minlength=valid.size(0))
        start = torch.cumsum(cut, 0) - cut
        self.pos = start[self.rows] + self.cols
        self.total = int(cut.sum())
        self.sample_row = self.rows.clone()

    with torch.no_grad():
        right = model(x, t, element_mask, point_mask)
        monkeypatch.setattr(PackedRows, "__init__", no_gap)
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
@pytest.mark.parametrize("smoothing", [0.0, 2.0])
def test_a_sparse_map_is_refined_on_its_valid_points_with_the_same_numbers(
    monkeypatch, start, num_steps, smoothing
):
    """The same numbers, bit for bit, with and without the learned smoothing step (gate open)."""
    from mapdiffusion import MapDiffusion, MapDiffusionConfig, polar
    from mapdiffusion import sparse as md

    torch.manual_seed(0)
    model = MapDiffusion(
        MapDiffusionConfig(
            codec=polar(20.0),
            denoiser=DenoiserConfig(kind="unet1d", hidden_dim=16, num_heads=2),
            t_trunc=8,
            smoothing=smoothing,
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


def test_masked_mean_over_one_entry_is_the_general_mean():
    from mapdiffusion.denoisers.layers import masked_mean

    torch.manual_seed(0)
    x = torch.randn(7, 5, 1, 4)
    mask = torch.rand(7, 5, 1) > 0.4
    w = mask.float()[..., None]
    general = (x * w).sum(2) / w.sum(2).clamp(min=1)
    assert torch.equal(masked_mean(x, mask, dim=2), general)
    assert torch.equal(masked_mean(x, mask, dim=-2), general)


@pytest.mark.parametrize(
    "kw",
    [
        {"kind": "unet1d"},
        {"kind": "unet1d", "channel_mult": (1, 2, 4), "cond_dim": 8},
        {"kind": "unet1d", "neighbours": 3},
        {"kind": "transformer"},
    ],
    ids=["unet", "unet-three-levels-cond", "unet-neighbours", "transformer"],
)
def test_forward_on_the_valid_points_is_forward_on_the_padded_map(kw):
    """``forward_valid`` (the U-Net packs the points straight from them) gives the padded forward's
    valid rows, and the same gradients."""
    config = DenoiserConfig(latent_dim=2, hidden_dim=16, num_heads=2, **kw)
    model = moved_off_identity(config)
    x, element_mask, point_mask = whole_map()
    extra = {"cond": torch.randn(1, 3, 8)} if kw.get("cond_dim") else {}
    t = torch.tensor([5])
    slot = point_mask.reshape(-1).nonzero().squeeze(1)
    x.requires_grad_(True)
    padded = model(x, t, element_mask, point_mask, **extra).reshape(-1, 2)[slot]
    (grad_padded,) = torch.autograd.grad(padded.square().sum(), x)
    values = x.detach().reshape(-1, 2)[slot].requires_grad_(True)
    valid = model.forward_valid(values, slot, t, element_mask, point_mask, **extra)
    (grad_valid,) = torch.autograd.grad(valid.square().sum(), values)
    assert padded.abs().max() > 1e-2
    torch.testing.assert_close(valid, padded, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grad_valid, grad_padded.reshape(-1, 2)[slot], atol=1e-5, rtol=1e-4)


def test_forward_valid_names_what_does_not_fit():
    model = moved_off_identity(DenoiserConfig(kind="unet1d", latent_dim=2, hidden_dim=16, num_heads=2))
    x, element_mask, point_mask = whole_map()
    slot = point_mask.reshape(-1).nonzero().squeeze(1)
    values = x.reshape(-1, 2)[slot]
    t = torch.tensor([5])
    with pytest.raises(ValueError, match="one row per valid point"):
        model.forward_valid(values[:-1], slot[:-1], t, element_mask, point_mask)
    with pytest.raises(ValueError, match=r"values must have shape \(S, D=2\)"):
        model.forward_valid(values[:, :1], slot, t, element_mask, point_mask)
    bad = values.clone()
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match="values holds NaN"):
        model.forward_valid(bad, slot, t, element_mask, point_mask)
    empty = torch.zeros_like(point_mask)
    out = model.forward_valid(values[:0], slot[:0], t, element_mask, empty)
    assert out.shape == (0, 2)


def many_rows(b=96, n=40, p=1, d=2, seed=0, prefix=True):
    """``b`` rows of sets (``p = 1``) or polylines of varied size; valid elements first or scattered."""
    gen = torch.Generator().manual_seed(seed)
    sizes = torch.randint(1, n + 1, (b,), generator=gen)
    sizes[5] = 0  # a row with nothing valid
    element_mask = torch.arange(n) < sizes[:, None]
    if not prefix:  # holes before each row's last valid element
        element_mask &= torch.rand(b, n, generator=gen) < 0.7
    lengths = torch.randint(1, p + 1, (b, n), generator=gen)
    point_mask = (torch.arange(p) < lengths[..., None]) & element_mask[..., None]
    return torch.randn(b, n, p, d, generator=gen), element_mask, point_mask


def test_row_buckets_sort_rows_and_cut_each_group_to_its_reach(monkeypatch):
    _, element_mask, point_mask = many_rows(b=100, n=30, p=4)
    groups = transformer.row_buckets(element_mask, point_mask)
    assert groups is not None and len(groups) == min(
        transformer.BUCKET_MAX, 100 // transformer.BUCKET_MIN_ROWS
    )
    rows = torch.cat([r for r, _, _ in groups])
    assert sorted(rows.tolist()) == [r for r in range(100) if r != 5]  # the empty row takes no pass
    valid = point_mask & element_mask[..., None]
    for r, n_k, p_k in groups:
        assert bool(valid[r].any(-1).any(0)[n_k - 1]) and not valid[r, n_k:].any()  # cut at the reach
        assert bool(valid[r].any(1).any(0)[p_k - 1]) and not valid[r, :, p_k:].any()
    sizes = [n_k * p_k for _, n_k, p_k in groups]
    assert sizes == sorted(sizes)
    dense = torch.ones(100, 30, dtype=torch.bool)
    assert transformer.row_buckets(dense, dense[..., None]) is None  # nothing to save
    assert transformer.row_buckets(element_mask[:40], point_mask[:40]) is None  # too few rows
    assert transformer.row_buckets(element_mask & False, point_mask & False) is None
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    assert transformer.row_buckets(element_mask, point_mask) is None  # traced programs stay padded


@pytest.mark.parametrize(
    "p, kw, prefix",
    [
        (1, {"depth": 1, "num_heads": 1}, True),
        (1, {"cond_dim": 8}, False),
        (6, {"neighbours": 3, "num_classes": 3}, False),
        (6, {"neighbours": 2, "context_polylines": True}, True),
    ],
    ids=["sets", "sets-cond-scattered", "polylines-neighbours-classes", "polylines-context"],
)
def test_bucketed_rows_give_the_one_pass_output(monkeypatch, p, kw, prefix):
    config = DenoiserConfig(
        kind="transformer", latent_dim=2, hidden_dim=16, num_heads=kw.pop("num_heads", 2), **kw
    )
    model = moved_off_identity(config)
    x, element_mask, point_mask = many_rows(p=p, prefix=prefix)
    b, n = element_mask.shape
    t = torch.randint(0, 20, (b,))  # a step per row: each group must take its own rows' steps
    extra = {}
    if config.num_classes:
        extra["element_class"] = torch.randint(0, 3, (b, n))
    if config.cond_dim:
        extra["cond"], extra["cond_mask"] = torch.randn(b, 3, 8), torch.rand(b, 3) < 0.8
    if config.context_polylines:
        extra["context_polylines"], extra["context_mask"] = torch.randn(b, 4, 5, 2), torch.rand(b, 4, 5) < 0.7
    x.requires_grad_(True)
    calls = []
    original = transformer.row_buckets
    monkeypatch.setattr(transformer, "row_buckets", lambda *a: calls.append(original(*a)) or calls[-1])
    cut = model(x, t, element_mask, point_mask, **extra)
    (grad_cut,) = torch.autograd.grad(cut.square().sum(), x)
    assert calls[0] is not None  # the bucketed path ran
    monkeypatch.setattr(transformer, "BUCKET_MAX", 1)  # one pass
    full = model(x, t, element_mask, point_mask, **extra)
    (grad_full,) = torch.autograd.grad(full.square().sum(), x)
    assert calls[-1] is None and full.abs().max() > 1e-2
    torch.testing.assert_close(cut, full, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grad_cut, grad_full, atol=1e-5, rtol=1e-4)


def test_a_group_cut_short_of_its_reach_would_change_the_output(monkeypatch):
    """The test above can fail: a group that drops its last valid element reads a different set."""
    model = moved_off_identity(DenoiserConfig(kind="transformer", latent_dim=2, hidden_dim=16, num_heads=2))
    x, element_mask, point_mask = many_rows()
    t = torch.full((x.size(0),), 5)
    original = transformer.row_buckets
    with torch.no_grad():
        right = model(x, t, element_mask, point_mask)
        monkeypatch.setattr(
            transformer, "row_buckets", lambda *a: [(r, max(n_k - 1, 1), p_k) for r, n_k, p_k in original(*a)]
        )
        wrong = model(x, t, element_mask, point_mask)
    assert not torch.allclose(right, wrong, atol=1e-3)


def _moved_refiner(kind: str, trust: bool = False, smoothing: float = 2.0):
    from mapdiffusion import MapDiffusion, MapDiffusionConfig, TrustConfig, polar

    torch.manual_seed(0)
    model = MapDiffusion(
        MapDiffusionConfig(
            codec=polar(20.0),
            denoiser=DenoiserConfig(kind=kind, hidden_dim=16, num_heads=2),
            t_trunc=8,
            smoothing=0.0 if trust else smoothing,
            trust=TrustConfig() if trust else None,
        )
    )
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape) * 0.05)
        if trust:  # the head refines every element, so the refinement shows
            from mapdiffusion.denoisers.trust import REFINED

            model.trust.choice.bias[REFINED] += 100.0
    return model


@pytest.mark.parametrize(
    "kind, trust, fill",
    [
        ("unet1d", False, "sparse"),
        ("transformer", False, "sparse"),
        ("unet1d", True, "sparse"),
        ("unet1d", False, "dense"),
        ("transformer", False, "dense"),
    ],
)
@pytest.mark.parametrize("shuffled", [False, True])
def test_refine_points_gives_refines_numbers_and_gradients_from_the_valid_points_alone(
    kind, trust, fill, shuffled
):
    """Bit for bit ``refine``'s values at the valid slots and the same gradients, whichever path
    (valid points, or the padded map for a trust head or a dense map) and in any slot order."""
    from mapdiffusion import sparse as md

    model = _moved_refiner(kind, trust)
    lengths = LENGTHS if fill == "sparse" else [20, 18, 16, 20]
    x, element_mask, point_mask = whole_map(lengths, p=256 if fill == "sparse" else 20, d=3)
    assert (point_mask.float().mean() < md.SPARSE_FILL) == (fill == "sparse")
    x = (x * torch.tensor([10.0, 1.0, 1.0])).requires_grad_(True)
    slot = point_mask.reshape(-1).nonzero().squeeze(1)
    if shuffled:
        slot = slot[torch.randperm(len(slot), generator=torch.Generator().manual_seed(3))]
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    ref = model.refine(x, element_mask, point_mask, num_steps=2, start="noised", generator=gen()).refined
    ref = ref.reshape(-1, 3)[slot]
    values = x.reshape(-1, 3)[slot]
    out = model.refine_points(
        values, slot, element_mask, point_mask, num_steps=2, start="noised", generator=gen()
    )
    assert torch.equal(out, ref)
    assert (out - values).abs().max() > 1e-3  # it did refine
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(7))
    params = [p for p in model.parameters() if p.requires_grad]
    g_ref = torch.autograd.grad((ref * w).sum(), [x, *params], allow_unused=True)
    g_out = torch.autograd.grad((out * w).sum(), [x, *params], allow_unused=True)
    for a, b in zip(g_ref, g_out):
        assert (a is None) == (b is None)
        if a is not None:
            assert torch.allclose(a, b, rtol=0, atol=1e-6)


def test_refine_points_calls_a_subclasss_own_refine():
    """A subclass that overrides ``refine`` (a stand-in, a custom sampler) is not bypassed."""
    import dataclasses

    from mapdiffusion import MapDiffusion

    class Shifted(MapDiffusion):
        def refine(self, online, element_mask=None, point_mask=None, **kw):
            out = super().refine(online, element_mask, point_mask, **kw)
            return dataclasses.replace(out, refined=out.refined + 1.0)

    x, element_mask, point_mask = whole_map(d=3)
    model = Shifted(_moved_refiner("unet1d").config)
    slot = point_mask.reshape(-1).nonzero().squeeze(1)
    values = x.reshape(-1, 3)[slot]
    with torch.no_grad():
        out = model.refine_points(values, slot, element_mask, point_mask)
        ref = model.refine(x, element_mask, point_mask).refined.reshape(-1, 3)[slot]
    assert torch.equal(out, ref)


def test_refine_points_names_what_does_not_fit():
    model = _moved_refiner("unet1d")
    x, element_mask, point_mask = whole_map(d=3)
    slot = point_mask.reshape(-1).nonzero().squeeze(1)
    values = x.reshape(-1, 3)[slot]
    with pytest.raises(ValueError, match=r"values must have shape \(V, D=3\)"):
        model.refine_points(values[:, :2], slot, element_mask, point_mask)
    with pytest.raises(ValueError, match="slot must index each of the"):
        model.refine_points(values[1:], slot[1:], element_mask, point_mask)  # a valid point missing
    twice = slot.clone()
    twice[1] = twice[0]
    with pytest.raises(ValueError, match="slot twice"):
        model.refine_points(values, twice, element_mask, point_mask)
    outside = slot.clone()
    outside[-1] = point_mask.numel()
    with pytest.raises(ValueError, match="slot must index"):
        model.refine_points(values, outside, element_mask, point_mask)
    with pytest.raises(ValueError, match="slot must be a long tensor"):
        model.refine_points(values, slot.to(torch.int32), element_mask, point_mask)
    bad = values.clone()
    bad[4, 1] = float("nan")
    with pytest.raises(ValueError, match="values holds NaN or inf"):
        model.refine_points(bad, slot, element_mask, point_mask)
    with pytest.raises(TypeError, match="values is torch.float64"):
        model.refine_points(values.double(), slot, element_mask, point_mask)
    with pytest.raises(ValueError, match="start must be"):
        model.refine_points(values, slot, element_mask, point_mask, start="sideways")
