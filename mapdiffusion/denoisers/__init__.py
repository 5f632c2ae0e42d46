"""Denoiser cores: networks that predict a correction to noisy map elements (1-D U-Net, Transformer).

All share one forward contract (:class:`Denoiser`); :func:`build_denoiser` picks one from its config."""

from mapdiffusion.denoisers.base import Denoiser, DenoiserConfig
from mapdiffusion.denoisers.transformer import TransformerDenoiser
from mapdiffusion.denoisers.trust import TrustConfig, TrustHead
from mapdiffusion.denoisers.unet1d import UNet1DDenoiser

CORES: dict[str, type[Denoiser]] = {"unet1d": UNet1DDenoiser, "transformer": TransformerDenoiser}


def build_denoiser(config: DenoiserConfig) -> Denoiser:
    """The core named by ``config.kind``."""
    return CORES[config.kind](config)


__all__ = [
    "CORES",
    "Denoiser",
    "DenoiserConfig",
    "TransformerDenoiser",
    "TrustConfig",
    "TrustHead",
    "UNet1DDenoiser",
    "build_denoiser",
]
