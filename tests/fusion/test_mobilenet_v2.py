"""MobileNet-v2 in torchvision's layout, the stem adaptation and the raster encoder."""

from __future__ import annotations

import math

import pytest
import torch

from mapdiffusion.fusion.mobilenet_v2 import MobileNetV2, RasterEncoder, adapt_input_conv, load_pretrained

# torchvision.models.MobileNet_V2_Weights.IMAGENET1K_V1.meta["num_params"]
TORCHVISION_NUM_PARAMS = 3_504_872


def test_the_layout_is_torchvisions():
    state = MobileNetV2().state_dict()
    assert (
        sum(
            v.numel()
            for k, v in state.items()
            if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))
        )
        == TORCHVISION_NUM_PARAMS
    )
    # 19 feature blocks: stem, 17 inverted residuals, the 1x1 head
    assert len(MobileNetV2().features) == 19 and len(state) == 314
    shapes = {
        "features.0.0.weight": (32, 3, 3, 3),
        "features.1.conv.0.0.weight": (32, 1, 3, 3),  # t = 1: depthwise first, no expansion
        "features.1.conv.1.weight": (16, 32, 1, 1),
        "features.1.conv.2.running_var": (16,),
        "features.2.conv.0.0.weight": (96, 16, 1, 1),  # t = 6: expand, depthwise, project
        "features.2.conv.1.0.weight": (96, 1, 3, 3),
        "features.2.conv.2.weight": (24, 96, 1, 1),
        "features.2.conv.3.weight": (24,),
        "features.17.conv.2.weight": (320, 960, 1, 1),
        "features.18.0.weight": (1280, 320, 1, 1),
        "classifier.1.weight": (1000, 1280),
    }
    for key, shape in shapes.items():
        assert tuple(state[key].shape) == shape, key


def test_residuals_where_stride_1_and_width_kept():
    blocks = MobileNetV2().features[1:18]
    assert [b.use_res_connect for b in blocks] == [
        False,
        False,
        True,
        False,
        True,
        True,
        False,
        True,
        True,
        True,
        False,
        True,
        True,
        False,
        True,
        True,
        False,
    ]


def test_stem_adaptation_keeps_the_response_to_a_constant_image():
    torch.manual_seed(0)
    w = torch.randn(32, 3, 3, 3)
    for c in (1, 3, 6, 9):
        adapted = adapt_input_conv(w, c)
        assert adapted.shape == (32, c, 3, 3)
        # a constant image of ones gives the same stem output as a constant RGB image
        assert torch.allclose(adapted.sum((1, 2, 3)), w.sum((1, 2, 3)), atol=1e-5), c
    # other counts: RGB tiled, cut and scaled by 3 / C (timm's rule)
    assert torch.allclose(adapt_input_conv(w, 5), torch.cat([w, w[:, :2]], 1) * 0.6)
    assert torch.equal(adapt_input_conv(w, 6)[:, 3:], adapt_input_conv(w, 6)[:, :3])
    with pytest.raises(ValueError, match="RGB stem"):
        adapt_input_conv(torch.randn(32, 4, 3, 3), 5)


def test_pretrained_weights_load_into_any_channel_count_and_a_truncated_encoder():
    torch.manual_seed(0)
    rgb = MobileNetV2().state_dict()
    six = MobileNetV2(in_channels=6)
    load_pretrained(six, rgb)
    assert torch.equal(six.features[5].conv[1][0].weight, rgb["features.5.conv.1.0.weight"])
    assert torch.allclose(six.features[0][0].weight, adapt_input_conv(rgb["features.0.0.weight"], 6))
    enc = RasterEncoder(6, 32, stride=8)
    enc.load_pretrained(rgb)
    assert torch.equal(enc.backbone.features[6].conv[2].weight, rgb["features.6.conv.2.weight"])
    with pytest.raises(RuntimeError, match="size mismatch"):
        load_pretrained(MobileNetV2(width_mult=0.5), rgb)
    with pytest.raises(KeyError, match="not a torchvision MobileNet-v2"):
        load_pretrained(six, {})


@pytest.mark.parametrize("stride", [2, 4, 8, 16, 32])
def test_raster_encoder_shapes_and_every_parameter_gets_a_gradient(stride):
    enc = RasterEncoder(6, 16, stride=stride, width_mult=0.5)
    x = torch.rand(2, 6, 64, 48)
    out = enc(x)
    assert out.shape == (2, 16, math.ceil(64 / stride), math.ceil(48 / stride))
    out.square().mean().backward()
    assert not [n for n, p in enc.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]


def test_raster_encoder_scenes_are_independent_in_eval():
    enc = RasterEncoder(6, 8, stride=8, width_mult=0.5).eval()
    x = torch.rand(3, 6, 32, 32)
    y = x.clone()
    y[1] = torch.rand(6, 32, 32)
    with torch.no_grad():
        a, b = enc(x), enc(y)
    assert torch.allclose(a[[0, 2]], b[[0, 2]], atol=1e-6) and not torch.allclose(a[1], b[1])


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match=r"raster must have shape \(B, 6, H, W\)"):
        RasterEncoder(6, 8)(torch.rand(1, 3, 32, 32))
    with pytest.raises(ValueError, match="stride must be one of"):
        RasterEncoder(6, 8, stride=3)
