"""Learned models: FUMP and its baselines (PyTorch)."""
