"""Planners behind one interface: learned and rule-based."""

import sim  # noqa: F401  (first: its SIMD pin, sim/__init__.py)
