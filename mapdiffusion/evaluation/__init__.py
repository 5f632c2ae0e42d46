"""Evaluation: an online-mapper error simulator, map metrics and classical smoothing baselines."""
