"""``bucketfill fit`` and ``bucketfill evaluate``: fit a GP on a CSV, evaluate a bundle on one.

The CSV has a header row; ``--x-cols`` names the input columns (comma-separated, in order) and
``--y-col`` the output column. Errors (missing file or column, non-numeric cells, a bad bundle)
end with one line on stderr and a non-zero exit status (via the CLI root's error mapping).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import click
import numpy as np

from bucketfill.core.errors import InputError

from .gp import VHGPR, HomoscedasticGP, _GPModel
from .metrics import evaluate as evaluate_metrics
from .sparse import SparseVHGPR

_KINDS: dict[str, type[_GPModel]] = {"vhgpr": VHGPR, "homoscedastic": HomoscedasticGP,
                                     "sparse-vhgpr": SparseVHGPR}


def read_csv(path: str | Path, x_cols: list[str], y_col: str) -> tuple[np.ndarray, np.ndarray]:
    """Columns ``x_cols`` as X (n, d) and ``y_col`` as y (n,) from a CSV with a header row."""
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as handle:
            rows = list(csv.reader(handle))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read CSV {p}: {exc}", field="data") from exc
    if not rows:
        raise InputError(f"CSV {p} is empty", field="data")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in [*x_cols, y_col] if c not in header]
    if missing:
        raise InputError(f"CSV {p} has no column(s) {', '.join(missing)} "
                         f"(columns: {', '.join(header)})", field="data")
    index = [header.index(c) for c in [*x_cols, y_col]]
    values = np.empty((len(rows) - 1, len(index)))
    for r, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise InputError(f"CSV {p} line {r} has {len(row)} fields, header has "
                             f"{len(header)}", field="data")
        for c, i in enumerate(index):
            try:
                values[r - 2, c] = float(row[i])
            except ValueError as exc:
                raise InputError(f"CSV {p} line {r} column {header[i]!r} is not a number: "
                                 f"{row[i]!r}", field="data") from exc
    return values[:, :-1], values[:, -1]


def _columns(text: str) -> list[str]:
    cols = [c.strip() for c in text.split(",") if c.strip()]
    if not cols:
        raise click.BadParameter("name at least one column", param_hint="--x-cols")
    return cols


def _report(metrics: dict[str, float], kind: str) -> None:
    click.echo(f"{'model':<14} {'n':>6} {'NMSE':>10} {'NLPD':>10}")
    click.echo(f"{kind:<14} {metrics['n']:>6d} {metrics['nmse']:>10.4f} {metrics['nlpd']:>10.4f}")
    click.echo(json.dumps({"model": kind, **metrics}, sort_keys=True))


@click.command("fit")
@click.option("--data", "data_path", required=True, type=click.Path(dir_okay=False),
              help="training CSV with a header row")
@click.option("--x-cols", required=True, help="input columns, comma-separated")
@click.option("--y-col", required=True, help="output column")
@click.option("--model", "kind", type=click.Choice(sorted(_KINDS)), default="vhgpr",
              show_default=True)
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="bundle directory to write")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--restarts", default=0, show_default=True, type=click.IntRange(min=0))
@click.option("--inducing", default=100, show_default=True, type=click.IntRange(min=1),
              help="sparse-vhgpr: inducing inputs per latent function")
def fit(data_path: str, x_cols: str, y_col: str, kind: str, out: str, seed: int,
        restarts: int, inducing: int) -> None:
    """Fit a GP on a CSV and write a model bundle; prints training NMSE/NLPD."""
    cols = _columns(x_cols)
    x, y = read_csv(data_path, cols, y_col)
    model: _GPModel
    if kind == "sparse-vhgpr":
        model = SparseVHGPR(num_inducing=inducing, seed=seed, input_names=cols).fit(x, y)
    else:
        model = _KINDS[kind](seed=seed, restarts=restarts, input_names=cols).fit(x, y)
    metrics = evaluate_metrics(model, x, y)
    model.save(out, metrics={"train": metrics})
    click.echo(f"wrote {kind} bundle to {out} (bound {model.bound_:.4f})")
    _report(metrics, kind)


@click.command("evaluate")
@click.option("--bundle", "bundle", required=True, type=click.Path(file_okay=False))
@click.option("--data", "data_path", required=True, type=click.Path(dir_okay=False),
              help="test CSV with the bundle's input columns and --y-col")
@click.option("--y-col", required=True, help="output column")
def evaluate(bundle: str, data_path: str, y_col: str) -> None:
    """Evaluate a model bundle on a CSV: NMSE and NLPD as a table and a JSON line."""
    from .bundle import read_manifest

    kind = read_manifest(bundle).get("kind")
    if kind not in _KINDS:
        raise InputError(f"bundle {bundle} holds a {kind!r}, not a GP model", field="bundle")
    model = _KINDS[str(kind)].load(bundle)
    x, y = read_csv(data_path, model.input_names, y_col)
    _report(evaluate_metrics(model, x, y), str(kind))
