"""mapdiffusion.export: the deterministic k-step refine as a program, against eager ``refine``.

The models are tiny and every parameter is moved off its zero initialisation, so the refiner is not
the identity (an identity refiner would pass any parity test).
"""

from __future__ import annotations

import functools
import sys

import pytest
import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, TrustConfig, cartesian, polar
from mapdiffusion.export import RefineProgram, _solve_by_elimination, export_onnx, export_refine, save_onnx
from mapdiffusion.smoothing import second_difference_matrix

N, P, TOL = 5, 6, 1e-5
CASES = {  # name: (core, classes, trust, neighbours, prediction, point_mask input, steps)
    "unet1d-class": ("unet1d", 4, False, 0, "x0", False, 2),
    "unet1d": ("unet1d", 0, False, 0, "x0", False, 2),
    "transformer-class": ("transformer", 4, False, 0, "x0", False, 2),
    "transformer": ("transformer", 0, False, 0, "x0", True, 3),
    "trust": ("transformer", 4, True, 4, "x0", True, 1),  # the recommended one-step refiner
}


CHOICE_SEED = 1
"""Seeds the trust head's choice weights, so the verdict is mixed (some elements refined, some held)."""


def _model(core, classes, trust, neighbours, prediction, *_, codec=None):
    torch.manual_seed(1)
    den = DenoiserConfig(
        kind=core, hidden_dim=16, depth=1, num_heads=2, num_classes=classes, neighbours=neighbours
    )
    cfg = MapDiffusionConfig(
        codec=codec or cartesian((30.0, 30.0)),
        denoiser=den,
        t_trunc=11,
        prediction=prediction,
        trust=TrustConfig(hidden_dim=16, smoothing=1.0) if trust else None,
    )
    model = MapDiffusion(cfg).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.03 * torch.randn_like(p))
        if trust:  # a per-element verdict: some elements are refined, others held
            torch.manual_seed(CHOICE_SEED)  # the same verdict whatever else the head holds
            model.trust.choice.weight.normal_(0, 1.0)
    return model


def _scene(classes: int, polar_features: bool = False):
    """Two scenes (m), the second with two padded elements (class -1, as padding often is); a NaN
    at an invalid point of the first. ``polar_features``: ``[distance (m), angle, heading (rad)]``."""
    g = torch.Generator().manual_seed(1)
    online = torch.randn(2, N, P, 2, generator=g).cumsum(2) * 2
    if polar_features:
        heading = torch.randn(2, N, P, 1, generator=g)
        online = torch.cat(
            [online.norm(dim=-1, keepdim=True), torch.atan2(online[..., 1:], online[..., :1]), heading], -1
        )
    element_mask = torch.ones(2, N, dtype=torch.bool)
    element_mask[1, -2:] = False
    point_mask = torch.ones(2, N, P, dtype=torch.bool)
    point_mask[0, 1, -2:] = False
    online[0, 1, -1] = float("nan")
    cls = None
    if classes:
        cls = torch.randint(0, classes, (2, N), generator=g)
        cls[1, -2:] = -1
    return online, element_mask, point_mask, cls


def _eager(model, online, element_mask, point_mask, cls, steps):
    with torch.no_grad():
        return model.refine(
            online,
            element_mask=element_mask,
            point_mask=point_mask,
            element_class=cls,
            num_steps=steps,
            start="deterministic",
            sampler="ddim",
            eta=0.0,
        )


def _close(actual, expected, tol=TOL):
    torch.testing.assert_close(torch.as_tensor(actual), expected, rtol=0.0, atol=tol, equal_nan=True)


@functools.cache
def _exported(name: str):
    """The model of a case and its program (traced once for all the tests below)."""
    case = CASES[name]
    model = _model(*case)
    model.train()  # export_refine traces in eval mode and gives the model its mode back
    program = export_refine(model, N, P, num_steps=case[6], batch_size=2, point_mask=case[5])
    assert model.training
    return model.eval(), program


def _inputs(name: str):
    online, em, pm, cls = _scene(CASES[name][1])
    if not CASES[name][5]:  # the program's point mask is all-valid: give refine the same
        pm = torch.ones_like(pm)
        online = torch.nan_to_num(online)
    return online, em, pm, cls


@pytest.mark.parametrize(
    "case, steps",
    [("unet1d-class", 1), ("unet1d", 3), ("transformer-class", 2), ("trust", 1), ("trust", 3), ("polar", 2)],
)
@pytest.mark.parametrize("prediction", ["x0", "epsilon", "v"])
def test_program_matches_refine(case, steps, prediction):
    core, classes, trust, neighbours, *_ = CASES["unet1d-class" if case == "polar" else case]
    codec = polar(30.0) if case == "polar" else None  # angles: (sin, cos) latents, 1 at masked points
    model = _model(core, classes, trust, neighbours, prediction, codec=codec)
    online, em, pm, cls = _scene(classes, polar_features=codec is not None)
    expected = _eager(model, online, em, pm, cls, steps)
    assert (expected.refined - online)[pm].abs().max() > 0.1  # the refiner moves the map
    with torch.no_grad():
        out = RefineProgram(model, steps)(online, em, pm, cls)
    refined, spread = out if trust else (out, None)
    _close(refined, expected.refined, 1e-6)
    if trust:
        _close(spread, expected.spread, 1e-6)
        chosen = set(expected.choice[em].tolist())
        assert chosen & {1, 3} and chosen & {0, 2}, chosen  # refined and held elements both


@pytest.mark.parametrize("name", list(CASES))
def test_torch_export_matches_refine(name):
    model, program = _exported(name)
    online, em, pm, cls = _inputs(name)
    expected = _eager(model, online, em, pm, cls, CASES[name][6])
    kwargs = {"element_class": cls} if cls is not None else {}
    if CASES[name][5]:
        kwargs["point_mask"] = pm
    with torch.no_grad():
        out = program.module()(online, em, **kwargs)
    refined = out[0] if model.trust is not None else out
    _close(refined, expected.refined)
    if model.trust is not None:
        _close(out[1], expected.spread)


@pytest.mark.parametrize("name", ["unet1d-class", "trust"])
def test_onnx_matches_refine(name, tmp_path):
    pytest.importorskip("onnxscript")
    ort = pytest.importorskip("onnxruntime")
    case = CASES[name]
    online, em, pm, cls = _inputs(name)
    path = tmp_path / "refine.onnx"
    if name == "trust":  # the program the torch.export test ran
        model, program = _exported(name)
        save_onnx(program, path)
    else:  # traced afresh by export_onnx
        model = _model(*case)
        export_onnx(model, path, N, P, num_steps=case[6], batch_size=2, point_mask=case[5])
    expected = _eager(model, online, em, pm, cls, case[6])
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    assert names == ["online", "element_mask"] + ["point_mask"] * case[5] + ["element_class"] * (
        cls is not None
    )
    feed = {"online": online, "element_mask": em, "point_mask": pm, "element_class": cls}
    out = session.run(None, {k: feed[k].numpy() for k in names})
    assert [o.name for o in session.get_outputs()] == ["refined", "spread"][: 1 + case[2]]
    _close(out[0], expected.refined)
    if case[2]:
        _close(out[1], expected.spread)


def test_elimination_solves_the_smoothing_systems_like_linalg_solve():
    g = torch.Generator().manual_seed(0)
    p = 7
    d = second_difference_matrix(p)
    w = (torch.rand(4, p, generator=g, dtype=torch.float64) > 0.3).to(torch.float64)
    a = torch.diag_embed(w) + 2.0 * (d.T @ d)
    a[0] = torch.eye(p, dtype=torch.float64)  # an element too short to smooth: the identity system
    b = torch.randn(4, p, 2, generator=g, dtype=torch.float64)
    torch.testing.assert_close(_solve_by_elimination(a, b), torch.linalg.solve(a, b), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(
        _solve_by_elimination(a, b[..., 0]), torch.linalg.solve(a, b[..., 0]), rtol=1e-10, atol=1e-10
    )


def test_bad_arguments_name_the_argument():
    model = _model("unet1d", 4, False, 0, "x0")
    online, em, pm, cls = _scene(4)
    program = RefineProgram(model, 1)
    with pytest.raises(ValueError, match=r"element_mask must have shape \(B, N\) = \(2, 5\)"):
        program(online, em[:, :-1])
    with pytest.raises(ValueError, match=r"online must have shape .*D=2"):
        program(online[..., :1], em)
    with pytest.raises(ValueError, match=r"point_mask must have shape \(B, N, P\)"):
        program(online, em, pm[..., :-1])
    with pytest.raises(
        ValueError, match=r"element_class must be an integer tensor of shape \(B, N\) = \(2, 5\)"
    ):
        program(online, em, pm, cls[:1])
    with pytest.raises(TypeError, match="element_mask must have dtype torch.bool"):
        program(online, em.long())
    with pytest.raises(ValueError, match="num_elements must be an integer >= 1, got 0"):
        export_refine(model, 0, P)
    with pytest.raises(ValueError, match=r"num_steps must be an integer in \[1, t_trunc=11\], got 12"):
        export_refine(model, N, P, num_steps=12)
    with pytest.raises(ValueError, match="online must have shape"):
        export_refine(model, N, 1)  # P = 1 is below min_points
    plain = _model("unet1d", 0, False, 0, "x0")
    with pytest.raises(
        ValueError, match="element_class was given but the model was built with num_classes=0"
    ):
        export_refine(plain, N, P, element_class=True)
    with pytest.raises(TypeError, match="model must be a MapDiffusion"):
        RefineProgram(model.denoiser)


def test_onnx_without_its_extra_names_the_extra(monkeypatch, tmp_path):
    _, program = _exported("unet1d")
    monkeypatch.setitem(sys.modules, "onnxscript", None)  # import fails as if not installed
    with pytest.raises(ImportError, match=r"pip install 'mapdiffusion\[export\]'"):
        save_onnx(program, tmp_path / "refine.onnx")
