"""MobileNet-v2 in plain torch, laid out as torchvision's, and the raster encoder built on it.

MTP (Cui et al., 2018) and DiffSemanticFusion encode an agent-centred BEV raster with
MobileNet-v2 (Sandler et al., 2018). torchvision's wheel does not load against this project's CPU
torch build (its compiled ops are missing), so the network is written here with torchvision's
module names and tensor shapes: a ``torchvision.models.mobilenet_v2`` state dict, such as the
ImageNet weights, loads with ``load_state_dict(strict=True)``.

* :class:`MobileNetV2`: ``features`` (a stem ``Conv-BN-ReLU6`` at stride 2, 17 inverted
  residual blocks, a 1 × 1 ``Conv-BN-ReLU6`` to 1280 channels) and ``classifier``
  (``Dropout``, ``Linear``);
* :func:`adapt_input_conv`: a pretrained RGB stem for a raster of any channel count, as timm
  does it (one channel: the sum over RGB; otherwise RGB tiled, cut to ``C`` and scaled by
  ``3 / C``; for ``C`` a multiple of 3 the response to a constant image is unchanged);
* :class:`RasterEncoder`: the features up to a chosen stride and a 1 × 1 projection, a BEV
  feature map for the fusion.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import nn

# (expansion t, channels c, repeats n, first stride s) of each stage, Sandler et al. Table 2
INVERTED_RESIDUAL_SETTING = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)


def make_divisible(value: float, divisor: int = 8) -> int:
    """The nearest multiple of ``divisor`` to ``value``, never below 90 % of it (torchvision's rule)."""
    out = max(divisor, int(value + divisor / 2) // divisor * divisor)
    return out + divisor if out < 0.9 * value else out


class ConvBNReLU6(nn.Sequential):
    """``Conv2d`` (no bias) → ``BatchNorm2d`` → ``ReLU6`` at submodule names 0, 1, 2."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, groups: int = 1) -> None:
        super().__init__(
            nn.Conv2d(cin, cout, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU6(inplace=True),
        )


class InvertedResidual(nn.Module):
    """Expand (1 × 1, unless ``t = 1``), depthwise 3 × 3, project (1 × 1, linear); a residual
    connection where the stride is 1 and the width does not change."""

    def __init__(self, cin: int, cout: int, stride: int, expansion: int) -> None:
        super().__init__()
        if stride not in (1, 2):
            raise ValueError(f"stride must be 1 or 2, got {stride}")
        hidden = int(round(cin * expansion))
        self.use_res_connect = stride == 1 and cin == cout
        layers: list[nn.Module] = [] if expansion == 1 else [ConvBNReLU6(cin, hidden, kernel=1)]
        layers += [
            ConvBNReLU6(hidden, hidden, stride=stride, groups=hidden),
            nn.Conv2d(hidden, cout, 1, bias=False),
            nn.BatchNorm2d(cout),
        ]
        self.conv = nn.Sequential(*layers)
        self.out_channels = cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(x) if self.use_res_connect else self.conv(x)


class MobileNetV2(nn.Module):
    """MobileNet-v2 with torchvision's names and shapes (see the module docstring).

    Args:
        num_classes: outputs of the classifier.
        width_mult: channel multiplier of every layer.
        in_channels: channels of the input image (3 for RGB; a raster's class count).
        dropout: dropout before the classifier.

    Shapes:
        input ``(B, in_channels, H, W)``; :meth:`forward` returns ``(B, num_classes)``,
        ``features(x)`` ``(B, 1280·max(1, width_mult), ⌈H/32⌉, ⌈W/32⌉)``.
    """

    def __init__(
        self, num_classes: int = 1000, width_mult: float = 1.0, in_channels: int = 3, dropout: float = 0.2
    ) -> None:
        super().__init__()
        if in_channels < 1 or num_classes < 1 or width_mult <= 0:
            raise ValueError(
                f"in_channels and num_classes must be >= 1 and width_mult > 0, got "
                f"{in_channels}, {num_classes}, {width_mult}"
            )
        cin = make_divisible(32 * width_mult)
        self.last_channel = make_divisible(1280 * max(1.0, width_mult))
        layers: list[nn.Module] = [ConvBNReLU6(in_channels, cin, stride=2)]
        self.strides = [2]
        for t, c, n, s in INVERTED_RESIDUAL_SETTING:
            cout = make_divisible(c * width_mult)
            for i in range(n):
                layers.append(InvertedResidual(cin, cout, s if i == 0 else 1, t))
                self.strides.append(self.strides[-1] * (s if i == 0 else 1))
                cin = cout
        layers.append(ConvBNReLU6(cin, self.last_channel, kernel=1))
        self.strides.append(self.strides[-1])
        self.features = nn.Sequential(*layers)
        self.classifier = nn.Sequential(nn.Dropout(dropout), nn.Linear(self.last_channel, num_classes))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, 0.01)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.features(x)
        return self.classifier(torch.flatten(nn.functional.adaptive_avg_pool2d(x, 1), 1))


def adapt_input_conv(weight: torch.Tensor, in_channels: int) -> torch.Tensor:
    """A stem kernel ``(O, 3, k, k)`` made to read ``in_channels`` input channels (see the module
    docstring); the weight is not modified.

    Raises:
        ValueError: ``weight`` is not ``(O, 3, k, k)`` while ``in_channels != 3``, or
            ``in_channels < 1``.
    """
    if in_channels < 1:
        raise ValueError(f"in_channels must be >= 1, got {in_channels}")
    if in_channels == weight.shape[1]:
        return weight.clone()
    if weight.dim() != 4 or weight.shape[1] != 3:
        raise ValueError(f"weight must be an RGB stem kernel (O, 3, k, k), got {tuple(weight.shape)}")
    w = weight.float()
    if in_channels == 1:
        out = w.sum(dim=1, keepdim=True)
    else:
        tiles = math.ceil(in_channels / 3)
        out = w.repeat(1, tiles, 1, 1)[:, :in_channels] * (3.0 / in_channels)
    return out.to(weight.dtype)


def load_pretrained(
    model: MobileNetV2, state_dict: Mapping[str, torch.Tensor], classifier: bool = False
) -> None:
    """Load a torchvision MobileNet-v2 state dict into ``model``, adapting its RGB stem to the
    model's input channels (:func:`adapt_input_conv`). Blocks past a truncated ``features`` are
    skipped; the classifier is loaded only when ``classifier`` (a raster encoder has its own head).

    Raises:
        KeyError: the state dict has no stem (not a torchvision MobileNet-v2).
        RuntimeError: it does not fit the model (another width, or missing blocks).
    """
    stem = "features.0.0.weight"
    if stem not in state_dict:
        raise KeyError(f"state_dict has no {stem!r}: not a torchvision MobileNet-v2 state dict")
    blocks = len(model.features)

    def kept(key: str) -> bool:
        if key.startswith("features."):
            return int(key.split(".")[1]) < blocks
        return classifier or not key.startswith("classifier.")

    state = {k: v for k, v in state_dict.items() if kept(k)}
    state[stem] = adapt_input_conv(state[stem], model.features[0][0].in_channels)
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if classifier or not k.startswith("classifier.")]
    if missing or unexpected:
        raise RuntimeError(f"state_dict does not fit: missing {missing[:5]}, unexpected {unexpected[:5]}")


class RasterEncoder(nn.Module):
    """A BEV raster to a feature map: MobileNet-v2's features up to ``stride``, then 1 × 1 to
    ``out_channels``.

    Args:
        in_channels: raster channels.
        out_channels: channels of the returned feature map.
        stride: output stride, one of 2, 4, 8, 16, 32 (the deepest block at that stride is kept).
        width_mult: MobileNet-v2's channel multiplier.

    Shapes:
        raster ``(B, in_channels, H, W)``. Returns ``(B, out_channels, ⌈H/stride⌉, ⌈W/stride⌉)``.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 8, width_mult: float = 1.0) -> None:
        super().__init__()
        net = MobileNetV2(width_mult=width_mult, in_channels=in_channels)
        if stride not in net.strides:
            raise ValueError(f"stride must be one of {sorted(set(net.strides))}, got {stride}")
        last = max(i for i, s in enumerate(net.strides) if s == stride)
        self.backbone = net
        self.backbone.features = net.features[: last + 1]
        del self.backbone.classifier
        block = self.backbone.features[-1]
        width = block.out_channels if isinstance(block, InvertedResidual) else block[1].num_features
        self.project = nn.Conv2d(width, out_channels, 1)
        self.in_channels, self.stride = in_channels, stride

    def load_pretrained(self, state_dict: Mapping[str, torch.Tensor]) -> None:
        """Load torchvision MobileNet-v2 weights (e.g. ImageNet's) into the backbone
        (:func:`load_pretrained`); the projection keeps its own initialisation."""
        load_pretrained(self.backbone, state_dict)

    def forward(self, raster: torch.Tensor) -> torch.Tensor:
        if raster.dim() != 4 or raster.shape[1] != self.in_channels:
            raise ValueError(
                f"raster must have shape (B, {self.in_channels}, H, W), got {tuple(raster.shape)}"
            )
        return self.project(self.backbone.features(raster))
