"""Learned models: FUMP and its baselines (PyTorch)."""

import sim  # noqa: F401  (first: its SIMD pin, sim/__init__.py)
