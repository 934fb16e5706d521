"""Experiments: the composition root (data generation, training, evaluation, reports)."""
