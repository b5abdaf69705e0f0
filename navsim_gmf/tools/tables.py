"""Markdown tables for reports (demo, smoke, benchmarks): one formatter for all."""

from __future__ import annotations

from typing import Iterable, Optional, Sequence


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[object]], right_aligned: Optional[Sequence[bool]] = None) -> str:
    """A Markdown table; cells are ``str()``-ed, so format numbers before passing them.

    :param right_aligned: per column, whether to right-align it (numbers); default: every column
        but the first.
    """
    header = [str(cell) for cell in header]
    if right_aligned is None:
        right_aligned = [index > 0 for index in range(len(header))]
    if len(right_aligned) != len(header):
        raise ValueError(f"right_aligned has {len(right_aligned)} entries for {len(header)} columns")
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" if right else "---" for right in right_aligned) + "|"]
    for row in rows:
        cells = [str(cell) for cell in row]
        if len(cells) != len(header):
            raise ValueError(f"a row has {len(cells)} cells for {len(header)} columns: {cells}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
