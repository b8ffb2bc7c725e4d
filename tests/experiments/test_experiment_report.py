"""The report folder writer: Markdown, JSON (NaN as null), PNG figures."""

from __future__ import annotations

import json
import math

import pytest

from bucketfill.core.errors import InputError
from bucketfill.experiments.report import Report, markdown_table, new_figure, text_table

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_json_writes_nan_as_null(tmp_path) -> None:
    r = Report(tmp_path / "r", "t")
    path = r.json("x.json", {"a": math.nan, "b": [1.5, math.inf], "c": {"d": 2}})
    assert json.loads(path.read_text()) == {"a": None, "b": [1.5, None], "c": {"d": 2}}


def test_figure_is_a_png_referenced_in_the_markdown(tmp_path) -> None:
    r = Report(tmp_path / "r", "Title")
    fig, axes = new_figure()
    axes[0][0].plot([0, 1], [1, 0])
    path = r.figure("f.png", fig, "a line")
    assert path.read_bytes()[:8] == PNG_MAGIC
    md = r.write().read_text()
    assert md.startswith("# Title") and "![a line](f.png)" in md
    assert [p.name for p in (tmp_path / "r").iterdir()] .count("f.png") == 1
    assert not [p for p in (tmp_path / "r").iterdir() if p.name.startswith(".")]


def test_markdown_table_has_header_rule_and_rows() -> None:
    lines = markdown_table(["a", "b"], [[1, 2], [3, 4]]).splitlines()
    assert lines == ["| a | b |", "|---|---|", "| 1 | 2 |", "| 3 | 4 |"]


def test_text_table_aligns_columns() -> None:
    lines = text_table(["name", "v"], [["x", "10.5"], ["longer", "1"]]).splitlines()
    assert len({len(line) for line in lines}) == 1


def test_report_refuses_a_file_as_folder(tmp_path) -> None:
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        Report(f, "t")
