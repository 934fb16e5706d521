"""The one home of number and table formatting (experiments.kit.tables)."""
import pytest

from experiments.kit.tables import cell, header, row, signed_cell


def test_a_header_rule_has_one_column_per_name_and_rows_escape_pipes():
    head, rule = header("variant", "max |Δ plan| [m]", "PDMS")
    assert head == "| variant | max \\|Δ plan\\| [m] | PDMS |"
    assert rule == "|---|---|---|"
    # Read as GitHub Markdown reads it: unescaped pipes split the cells.
    assert len(head.replace("\\|", "").strip("|").split("|")) == rule.count("---")
    assert row("fump", 0.5, None) == "| fump | 0.5 | None |"
    with pytest.raises(ValueError, match="at least one column"):
        header()


def test_cells_of_missing_and_signed_values():
    assert cell(None) == cell(float("nan")) == cell("x") == "–"
    assert cell(0.12345) == "0.123" and cell(2, 1, " %") == "2.0 %"
    assert signed_cell(0.04) == "0.0" and signed_cell(-0.26) == "-0.3"
    assert signed_cell(0.26) == "+0.3" and signed_cell(None) == "–"
