"""Studies composed of the stages: the study (``study``), the fixed protocol (``protocol``),
the guard, robustness, sweeps, DAgger, lane choice, the dev set's optimism and the report."""
