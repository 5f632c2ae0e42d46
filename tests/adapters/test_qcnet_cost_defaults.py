"""The default refiners of the QCNet adapter's stages: the cheap ones, and every keyword still wins.

Their cost is measured by ``benchmarks/qcnet_cost.py`` (timings never live in unit tests); here:
which core and size each stage gets, that a keyword replaces the default, and that the defaults
stay the identity until trained.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mapdiffusion.adapters.qcnet import STAGES, default_diffusion, with_ground_truth, wrap_map_encoder
from mapdiffusion.adapters.qcnet_stages import DEFAULT_DENOISERS
from mapdiffusion.denoisers.transformer import TransformerDenoiser
from mapdiffusion.denoisers.unet1d import UNet1DDenoiser
from mapdiffusion.models.map_heterodata import map_to_heterodata
from mapdiffusion.models.qcnet_map_encoder import QCNetMapEncoder
from mapdiffusion.synthetic import synthetic_scene

#: What ``default_diffusion`` built before issue 15, for every stage.
OLD = dict(hidden_dim=64, depth=2, num_heads=4)


def encoder_and_scene(input_dim):
    """A small reference encoder and one synthetic road: the online map (the ground truth moved)
    carrying its ground truth."""
    torch.manual_seed(0)
    encoder = QCNetMapEncoder(
        "argoverse_v2",
        input_dim,
        hidden_dim=16,
        num_historical_steps=3,
        pl2pl_radius=30.0,
        num_freq_bands=4,
        num_layers=1,
        num_heads=2,
        head_dim=8,
        dropout=0.0,
    ).eval()
    rng = np.random.default_rng(0)
    polylines, classes = synthetic_scene(rng, num_points=6)
    if input_dim == 3:
        polylines = [np.c_[p, 0.05 * p[:, 0]] for p in polylines]
    online = [p + rng.normal(scale=0.3, size=(1, input_dim)) for p in polylines]
    succ = [(i, i + 1) for i in range(0, len(polylines) - 1, 3)]
    data = with_ground_truth(
        map_to_heterodata(online, classes, successors=succ),
        map_to_heterodata(polylines, classes, successors=succ),
    )
    return encoder, data


def outputs_equal(a, b):
    return all(torch.equal(a[k], b[k]) for k in ("x_pt", "x_pl"))


@pytest.mark.parametrize("stage", STAGES)
def test_each_stage_gets_its_default_denoiser(stage):
    denoiser = default_diffusion(stage, 2).config.denoiser
    for key, value in DEFAULT_DENOISERS[stage].items():
        assert getattr(denoiser, key) == value
    expected = TransformerDenoiser if stage == "pl2pl" else UNet1DDenoiser
    assert type(default_diffusion(stage, 2).denoiser) is expected


@pytest.mark.parametrize("stage", STAGES)
def test_the_defaults_are_smaller_than_before(stage):
    new = sum(p.numel() for p in default_diffusion(stage, 2).parameters())
    old = sum(p.numel() for p in default_diffusion(stage, 2, core="transformer", **OLD).parameters())
    assert new < old / 4


@pytest.mark.parametrize("stage", ["pt2pl", "cart"])
def test_core_and_size_keywords_replace_the_defaults(stage):
    model = default_diffusion(stage, 2, core="transformer", hidden_dim=32, num_heads=4)
    denoiser = model.config.denoiser
    assert type(model.denoiser) is TransformerDenoiser
    assert (denoiser.kind, denoiser.hidden_dim, denoiser.num_heads) == ("transformer", 32, 4)
    assert denoiser.depth == DEFAULT_DENOISERS[stage]["depth"]  # what was not given stays the default
    assert default_diffusion(stage, 2, kind="transformer").config.denoiser.kind == "transformer"


def test_pl2pl_still_refuses_the_unet():
    with pytest.raises(ValueError, match="core='transformer'"):
        default_diffusion("pl2pl", 2, core="unet1d")
    assert default_diffusion("pl2pl", 2, core="transformer").config.denoiser.kind == "transformer"


@pytest.mark.parametrize("input_dim", [2, 3])
def test_default_refiners_leave_the_encoder_bit_identical_until_trained(input_dim):
    encoder, data = encoder_and_scene(input_dim)
    with torch.no_grad():
        reference = encoder(data)
    handle = wrap_map_encoder(encoder, stages=STAGES, data=data)
    assert [type(handle.diffusion[s].denoiser) for s in ("pt2pl", "pl2pl")] == [
        UNet1DDenoiser,
        TransformerDenoiser,
    ]
    with torch.no_grad():
        assert outputs_equal(encoder(data), reference)
        gen = torch.Generator().manual_seed(0)
        for p in handle.parameters():  # off the identity start: now the refiners move the map
            p.add_(torch.randn(p.shape, generator=gen) * 0.05)
        assert not outputs_equal(encoder(data), reference)
    handle.remove()
    with torch.no_grad():
        assert outputs_equal(encoder(data), reference)
