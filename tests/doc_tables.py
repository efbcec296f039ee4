"""Read the figure tables of the docs, so that tests can hold them to the runs that made them
(``tests/test_study_figures.py``, ``tests/test_sweep_run.py``)."""

from __future__ import annotations

from pathlib import Path

DOCS_DIR = Path(__file__).resolve().parent.parent / "docs"


def table_rows(path: Path, header: str) -> list[list[str]]:
    """The body rows of the markdown table whose header line is ``header``, as stripped cells;
    ValueError when the file holds no such table."""
    lines = path.read_text(encoding="utf-8").splitlines()
    start = lines.index(header)
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([part.strip() for part in line.strip().strip("|").split("|")])
    return rows


def number_matches(value: float, text: str) -> bool:
    """``text`` is ``value`` rounded to the decimals it shows (a minus sign may be U+2212)."""
    decimals = len(text.split(".")[1]) if "." in text else 0
    return abs(value - float(text.replace("\u2212", "-"))) <= 0.5 * 10 ** -decimals + 1e-12
