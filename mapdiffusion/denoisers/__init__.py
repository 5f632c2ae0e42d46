"""Denoiser cores: networks that predict clean map elements from noisy ones (1-D U-Net, Transformer)."""
