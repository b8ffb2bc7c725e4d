"""A report folder: ``report.md`` (Markdown), JSON files and PNG figures (matplotlib, Agg).

Every experiment writes through a :class:`Report`: sections of Markdown in order, tables, JSON
results and figures, all into one folder. Writing is atomic per file (a temporary file renamed
into place), so an interrupted run never leaves a half-written JSON behind.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

from matplotlib.figure import Figure

from bucketfill.core.errors import InputError


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_safe(value: Any) -> Any:
    """NaN and infinities become ``null`` (JSON has no such numbers); numpy scalars become
    Python numbers."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, str):
        return _json_safe(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def fmt(value: Any, digits: int = 1) -> str:
    """A number for a table: fixed ``digits``, ``-`` for None/NaN."""
    if value is None:
        return "-"
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    v = float(value)
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub Markdown table of already formatted cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def text_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """The same table aligned in plain text (for the terminal)."""
    cells = [list(map(str, header))] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    out = ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    out.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(out)


class Report:
    """A report folder ``out`` with a title; :meth:`write` renders ``report.md``."""

    def __init__(self, out: str | os.PathLike[str], title: str) -> None:
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"{self.out} exists and is not a folder", field="out")
        self.out.mkdir(parents=True, exist_ok=True)
        self.title = title
        self.parts: list[str] = []
        self.files: list[str] = []

    def section(self, heading: str, text: str = "") -> None:
        self.parts.append(f"## {heading}\n\n{text.strip()}\n" if text else f"## {heading}\n")

    def text(self, text: str) -> None:
        self.parts.append(text.strip() + "\n")

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
        self.parts.append(markdown_table(header, rows) + "\n")

    def json(self, name: str, obj: Any) -> Path:
        """Write ``obj`` to ``name`` (a ``.json`` file in the folder); NaN is written as null."""
        path = self.out / name
        _atomic_write(path, (json.dumps(_json_safe(obj), indent=1, allow_nan=False) + "\n")
                      .encode())
        self.files.append(name)
        return path

    def figure(self, name: str, fig: Figure, caption: str) -> Path:
        """Save ``fig`` as the PNG ``name`` and reference it in the report."""
        path = self.out / name
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".png", dir=self.out)
        os.close(fd)
        try:
            fig.savefig(tmp, dpi=110, bbox_inches="tight")
            os.replace(tmp, path)
        finally:
            Path(tmp).unlink(missing_ok=True)
        self.parts.append(f"![{caption}]({name})\n\n*{caption}*\n")
        self.files.append(name)
        return path

    def markdown(self) -> str:
        return f"# {self.title}\n\n" + "\n".join(self.parts)

    def write(self, name: str = "report.md") -> Path:
        path = self.out / name
        _atomic_write(path, self.markdown().encode())
        return path


def new_figure(ncols: int = 1, nrows: int = 1, size: tuple[float, float] = (5.0, 3.6),
               ) -> tuple[Figure, Any]:
    """A matplotlib Figure (no pyplot state) with a grid of axes."""
    fig = Figure(figsize=(size[0] * ncols, size[1] * nrows))
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes
