"""Numbers and tables for the reports: one home for how a value is written.

``cell`` writes a number to a fixed number of decimals ("–" when missing or not finite),
``signed_cell`` a signed change (a value that rounds to zero unsigned), ``row_value`` reads a
dotted key ("lt/l2_avg", "cegr/all/l2_avg") out of a result row.
"""
from __future__ import annotations

import math


def cell(v, nd: int = 3, suffix: str = "") -> str:
    """A number for a table, or "–" when it is missing or not finite."""
    if v is None or isinstance(v, str) or not math.isfinite(float(v)):
        return "–"
    return f"{float(v):.{nd}f}{suffix}"


def signed_cell(v: float | None, nd: int = 1) -> str:
    """A signed number, "–" when missing; one that rounds to zero is written unsigned."""
    if v is None or not math.isfinite(v):
        return "–"
    text = f"{v:+.{nd}f}"
    return f"{0:.{nd}f}" if float(text) == 0 else text


def row_value(row: dict, key: str):
    """The value at a dotted key of a result row ("lt/l2_avg"; "cegr/all/l2_avg" reads the
    CEGR table's "all/l2_avg"), None where the row has none."""
    v = row
    parts = key.split("/")
    if parts[0] == "cegr":
        return row.get("cegr", {}).get("/".join(parts[1:]))
    for p in parts:
        v = v.get(p) if isinstance(v, dict) else None
    return v
