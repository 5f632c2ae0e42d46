"""Coordinate codecs: map physical map descriptors to and from the normalised space the denoiser works in."""
