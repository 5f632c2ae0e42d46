"""Benchmarks behind the `mapdiffusion` console script: map denoising and downstream prediction."""
