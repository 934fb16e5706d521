"""Experiments: the composition root (data generation, training, evaluation, reports)."""

import sim  # noqa: F401  (first: its SIMD pin, sim/__init__.py)
