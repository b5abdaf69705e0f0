"""navsim_gmf.tools.tables.markdown_table."""

import pytest

from navsim_gmf.tools.tables import markdown_table


def test_markdown_table_exact():
    table = markdown_table(["name", "value"], [["a", "1.00"], ["b", 2]])
    assert table == "| name | value |\n|---|---:|\n| a | 1.00 |\n| b | 2 |"
    assert markdown_table(["x", "y"], [], right_aligned=[True, False]).splitlines()[1] == "|---:|---|"


def test_markdown_table_refuses_ragged_rows():
    with pytest.raises(ValueError, match="2 cells for 3 columns"):
        markdown_table(["a", "b", "c"], [["1", "2"]])
    with pytest.raises(ValueError, match="right_aligned"):
        markdown_table(["a"], [], right_aligned=[True, True])
