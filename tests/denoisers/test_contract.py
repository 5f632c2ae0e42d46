"""The contract every denoiser core must keep (STYLE.md, habit 13)."""

import io

import pytest
import torch

from mapdiffusion.denoisers import CORES, DenoiserConfig, build_denoiser

VARIANTS = [
    pytest.param(dict(kind=kind, **extra), id=f"{kind}-{name}")
    for kind in sorted(CORES)
    for name, extra in [
        ("plain", {}),
        ("cond+classes", dict(cond_dim=6, num_classes=4)),
        ("neighbours", dict(neighbours=4, num_classes=4)),
        ("neighbours+context", dict(neighbours=4, num_classes=4, context_polylines=True)),
        ("neighbours+ends", dict(neighbours=4, neighbour_ends=2, num_classes=4)),
    ]
] + [
    pytest.param(dict(kind="transformer", set_inducing=m, **extra), id=f"transformer-inducing{m}-{name}")
    for m, name, extra in [(3, "plain", {}), (2, "cond+classes", dict(cond_dim=6, num_classes=4))]
]
B, N, P, D, M = 3, 5, 9, 2, 4


def _model(variant, **overrides):
    torch.manual_seed(0)
    cfg = DenoiserConfig(latent_dim=D, hidden_dim=32, depth=1, num_heads=4, **{**variant, **overrides})
    model = build_denoiser(cfg)
    _randomise_zero_init(model)
    return model.eval()


def _randomise_zero_init(model):
    """Zero-initialised layers (output, adaLN-Zero) block every gradient at init: give them values."""
    with torch.no_grad():
        for p in model.parameters():
            if p.abs().max() == 0:
                p.normal_(0, 0.05)


def _inputs(variant, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, N, P, D, generator=g).to(dtype)
    t = torch.randint(1, 50, (B,), generator=g)
    em = torch.ones(B, N, dtype=torch.bool)
    em[1, 3:] = False
    pm = torch.ones(B, N, P, dtype=torch.bool)
    pm[0, 1, 6:] = False
    kw = dict(element_mask=em, point_mask=pm)
    if variant.get("cond_dim"):
        kw["cond"] = torch.randn(B, M, variant["cond_dim"], generator=g).to(dtype)
        cm = torch.ones(B, M, dtype=torch.bool)
        cm[2, 1:] = False
        kw["cond_mask"] = cm
    if variant.get("num_classes"):
        kw["element_class"] = torch.randint(0, variant["num_classes"], (B, N), generator=g)
    if variant.get("context_polylines"):
        kw["context_polylines"] = torch.randn(B, M, 3, D, generator=g).to(dtype)
        ctx_mask = torch.ones(B, M, 3, dtype=torch.bool)
        ctx_mask[0, 2, 1:] = False
        ctx_mask[2, 3] = False
        kw["context_mask"] = ctx_mask
    return x, t, kw


def _valid(kw):
    return (kw["point_mask"] & kw["element_mask"][..., None])[..., None]


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shape_and_dtype(variant, dtype):
    model = _model(variant).to(dtype)
    x, t, kw = _inputs(variant, dtype=dtype)
    out = model(x, t, **kw)
    assert out.shape == x.shape and out.dtype == dtype
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_parameter_receives_a_gradient(variant):
    model = _model(variant).train()
    x, t, kw = _inputs(variant)
    model(x, t, **kw).pow(2).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, f"{name} received no gradient"
        assert torch.isfinite(p.grad).all(), f"{name} has a non-finite gradient"
        assert p.grad.abs().sum() > 0, f"{name} received a zero gradient"


@pytest.mark.parametrize("variant", VARIANTS)
def test_batch_independence(variant):
    model = _model(variant)
    x, t, kw = _inputs(variant)
    full = model(x, t, **kw)
    x2 = x.clone()
    x2[0] += 1.0
    changed = model(x2, t, **kw)
    assert torch.allclose(full[1:], changed[1:], atol=1e-6), "scene 0 leaked into other scenes"
    assert not torch.allclose(full[0], changed[0])
    for i in range(B):
        one = model(x[i : i + 1], t[i : i + 1], **{k: v[i : i + 1] for k, v in kw.items()})
        torch.testing.assert_close(one[0], full[i], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
def test_permuting_elements_permutes_the_output(variant):
    model = _model(variant)
    x, t, kw = _inputs(variant)
    perm = torch.tensor([3, 0, 4, 1, 2])
    out = model(x, t, **kw)
    kw_p = {
        k: (v[:, perm] if k in ("element_mask", "point_mask", "element_class") else v) for k, v in kw.items()
    }
    out_p = model(x[:, perm], t, **kw_p)
    torch.testing.assert_close(out_p, out[:, perm], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("fill", [1e4, float("nan"), float("inf")])
def test_padded_entries_change_no_valid_output(variant, fill):
    model = _model(variant)
    x, t, kw = _inputs(variant)
    valid = _valid(kw)
    out = model(x, t, **kw)
    garbage = torch.where(valid, x, torch.full_like(x, fill))
    out_g = model(garbage, t, **kw)
    assert torch.equal(out_g[~valid.expand_as(x)], torch.zeros_like(out_g[~valid.expand_as(x)]))
    torch.testing.assert_close(out_g[valid.expand_as(x)], out[valid.expand_as(x)], atol=1e-5, rtol=1e-5)
    if "cond" in kw:
        cond = kw["cond"].clone()
        cond[~kw["cond_mask"]] = 1e3
        torch.testing.assert_close(model(x, t, **{**kw, "cond": cond}), out, atol=1e-5, rtol=1e-5)
    if "context_polylines" in kw:
        ctx = kw["context_polylines"].clone()
        ctx[~kw["context_mask"]] = fill
        out_c = model(x, t, **{**kw, "context_polylines": ctx})
        torch.testing.assert_close(out_c, out, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
def test_appending_padded_points_and_elements_changes_nothing(variant):
    model = _model(variant)
    x, t, kw = _inputs(variant)
    out = model(x, t, **kw)
    xp = torch.nn.functional.pad(x, (0, 0, 0, 3, 0, 2), value=7.0)
    kwp = dict(kw)
    kwp["element_mask"] = torch.nn.functional.pad(kw["element_mask"], (0, 2), value=False)
    kwp["point_mask"] = torch.nn.functional.pad(kw["point_mask"], (0, 3, 0, 2), value=False)
    if "element_class" in kw:
        kwp["element_class"] = torch.nn.functional.pad(kw["element_class"], (0, 2), value=0)
    outp = model(xp, t, **kwp)
    valid = _valid(kw).expand_as(x)
    torch.testing.assert_close(outp[:, :N, :P][valid], out[valid], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
def test_deterministic_in_eval_mode(variant):
    model = _model(variant, dropout=0.3)
    x, t, kw = _inputs(variant)
    assert torch.equal(model(x, t, **kw), model(x, t, **kw))
    model.train()
    torch.manual_seed(1)
    a = model(x, t, **kw)
    torch.manual_seed(2)
    assert not torch.equal(a, model(x, t, **kw)), "dropout had no effect in train mode"


@pytest.mark.parametrize("variant", VARIANTS)
def test_save_load_gives_bit_identical_outputs(variant):
    model = _model(variant)
    x, t, kw = _inputs(variant)
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    clone = build_denoiser(model.config)
    clone.load_state_dict(torch.load(buf, weights_only=True))
    assert torch.equal(clone.eval()(x, t, **kw), model(x, t, **kw))


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("num_points", [2, 3, 7, 20, 33])
def test_any_number_of_points(variant, num_points):
    model = _model(variant)
    x, t, kw = _inputs(variant)
    x = torch.randn(B, N, num_points, D)
    kw = {k: v for k, v in kw.items() if k != "point_mask"}
    assert model(x, t, **kw).shape == x.shape


@pytest.mark.parametrize("variant", VARIANTS)
def test_fresh_core_outputs_zero_residual(variant):
    torch.manual_seed(0)
    model = build_denoiser(DenoiserConfig(latent_dim=D, hidden_dim=32, depth=1, **variant))
    x, t, kw = _inputs(variant)
    assert torch.equal(model(x, t, **kw), torch.zeros_like(x))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(set_inducing=-1), "set_inducing must be 0 or >= 2"),
        (dict(set_inducing=1), "queries go unused"),
        (dict(kind="unet1d", set_inducing=4), "applies to the transformer core"),
    ],
)
def test_bad_set_inducing_names_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DenoiserConfig(**kwargs)


def test_inducing_tokens_replace_the_full_set_attention():
    """The inducing path is what runs (its own weights get gradients), and it computes something else."""
    full, induced = _model({"kind": "transformer"}), _model({"kind": "transformer", "set_inducing": 3})
    assert induced.blocks[0].inducing.shape == (3, 32) and full.blocks[0].inducing is None
    induced.load_state_dict(full.state_dict(), strict=False)  # every shared weight equal
    x, t, kw = _inputs({})
    assert not torch.allclose(full(x, t, **kw), induced(x, t, **kw), atol=1e-4)
