"""Noise schedules, truncation and prediction parameterisations for map diffusion."""
