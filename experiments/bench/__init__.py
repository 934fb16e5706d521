"""Benchmark scripts (``fump bench``): each prints a ratio against a reference timed in the same
run (raw MuJoCo stepping, IPOPT, ...)."""
