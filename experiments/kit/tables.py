"""Numbers and tables for the reports: one home for how a value is written.

``cell`` writes a number to a fixed number of decimals ("–" when missing or not finite),
``signed_cell`` a signed change (a value that rounds to zero unsigned), ``row_value`` reads a
dotted key ("lt/l2_avg", "cegr/all/l2_avg") out of a result row. ``header`` and ``row`` are
the one Markdown table writer: every table of the reports, benchmarks and results starts
with ``header`` (its rule has as many columns as its names) and writes its lines with
``row`` (a "|" inside a cell is escaped, so it cannot split the cell).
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


def row(*cells) -> str:
    """One line of a Markdown table: the cells (as ``str``), a "|" inside one escaped."""
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"


def header(*columns: str) -> list[str]:
    """A Markdown table's header line and its rule, one column per name."""
    if not columns:
        raise ValueError("a table needs at least one column")
    return [row(*columns), "|" + "---|" * len(columns)]
