"""Coordinate codecs: physical map descriptors (m, rad, attributes) to and from the denoiser's
normalised latent space, so the denoiser itself is coordinate-agnostic."""

from mapdiffusion.codecs.feature_codec import (
    FeatureCodec,
    cartesian,
    codec_from_dict,
    polar,
    vectornet,
    wrap_angle,
)

__all__ = ["FeatureCodec", "cartesian", "codec_from_dict", "polar", "vectornet", "wrap_angle"]
