"""final-v1's primary endpoints restated with the statistics of ``v2`` (a reading of the
committed units; final-v1's findings stay as they were printed):

    python -m experiments.studies.restate

prints per endpoint the detectable difference on the normal line (v1) and the t line (v2)
with the design's degrees of freedom, what would reach the target, the IQM of each side and
the probability of improvement, with their stratified-bootstrap intervals
(experiments.kit.stats)."""

from __future__ import annotations

import dataclasses
import json

import sim  # noqa: F401  (MuJoCo before numpy)
from experiments.kit.tables import header
from experiments.studies.protocol import (
    RESULTS_DIR,
    load_protocol,
    primary_endpoints,
    protocol_units,
)


def table(n_boot: int = 10_000) -> list[str]:
    """The restated endpoints as markdown lines."""
    cfg = load_protocol()
    folder = RESULTS_DIR / cfg.name / "units"
    recs = [r for u in protocol_units(cfg)
            for r in json.loads((folder / f"{u}.json").read_text())["conditions"]["test"]]
    v1 = {r["endpoint"]: r for r in primary_endpoints(recs, cfg, n_boot)["endpoints"]}
    v2 = primary_endpoints(recs, dataclasses.replace(cfg, statistics="v2"), n_boot)
    lines = header("endpoint", "detectable, z (v1)", "detectable, t (v2)", "df", "target",
                   "what reaches it", f"IQM {cfg.treatment} / {cfg.baseline}",
                   f"P({cfg.treatment} > {cfg.baseline})")

    def ci(c: dict) -> str:
        return f"{c['point']:.3f} [{c['ci95'][0]:.3f}, {c['ci95'][1]:.3f}]"

    for r in v2["endpoints"]:
        iq = r["stratified"]["iqm"]
        lines.append(f"| {r['endpoint']} | {v1[r['endpoint']]['detectable']:.3f} | "
                     f"{r['detectable']:.3f} | {r['df']:.1f} | {r['target']:+.3f} | "
                     f"{r['reach']['text']} | {ci(iq['candidate'])} / {ci(iq['reference'])} | "
                     f"{ci(r['stratified']['probability_of_improvement'])} |")
    return lines


if __name__ == "__main__":
    print("\n".join(table()))
