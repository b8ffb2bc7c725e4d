"""``bucketfill fit`` / ``bucketfill evaluate`` on CSV files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bucketfill.cli import main
from bucketfill.models import VHGPR


def _write_csv(path: Path, n: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 3, (n, 2))
    y = np.sin(x[:, 0]) + 0.1 * (1 + x[:, 1]) * rng.standard_normal(n)
    lines = ["a,b,extra,y"] + [f"{a},{b},7,{v}" for (a, b), v in zip(x, y, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture()
def train_csv(tmp_path: Path) -> Path:
    return _write_csv(tmp_path / "train.csv", 40, 0)


def test_fit_writes_bundle_and_prints_table_and_json(train_csv, tmp_path, capsys) -> None:
    out = tmp_path / "bundle"
    code = main(["fit", "--data", str(train_csv), "--x-cols", "a,b", "--y-col", "y",
                 "--out", str(out), "--model", "vhgpr", "--seed", "1"])
    assert code == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[1].split()[:2] == ["model", "n"]
    record = json.loads(printed[-1])
    assert record["model"] == "vhgpr" and record["n"] == 40
    model = VHGPR.load(out)
    assert model.input_names == ["a", "b"] and model.seed == 1
    assert record["nlpd"] == pytest.approx(-model.log_predictive_density(
        model.train_X, model.train_y).mean())


def test_evaluate_prints_metrics_of_bundle(train_csv, tmp_path, capsys) -> None:
    out = tmp_path / "bundle"
    assert main(["fit", "--data", str(train_csv), "--x-cols", "a,b", "--y-col", "y",
                 "--out", str(out), "--model", "homoscedastic"]) == 0
    test_csv = _write_csv(tmp_path / "test.csv", 30, 1)
    capsys.readouterr()
    assert main(["evaluate", "--bundle", str(out), "--data", str(test_csv), "--y-col", "y"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    record = json.loads(lines[-1])
    assert record["model"] == "homoscedastic" and record["n"] == 30
    assert 0 < record["nmse"] < 1


def test_fit_with_missing_column_fails_with_one_line(train_csv, tmp_path, capsys) -> None:
    code = main(["fit", "--data", str(train_csv), "--x-cols", "a,zz", "--y-col", "y",
                 "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0
    assert len(err) == 1 and "no column(s) zz" in err[0]
    assert not (tmp_path / "b").exists()


def test_fit_with_non_numeric_cell_names_line(tmp_path, capsys) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("a,y\n1,2\nx,3\n")
    code = main(["fit", "--data", str(path), "--x-cols", "a", "--y-col", "y",
                 "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert code != 0 and "line 3 column 'a' is not a number" in err


def test_fit_with_missing_file_fails(tmp_path, capsys) -> None:
    code = main(["fit", "--data", str(tmp_path / "none.csv"), "--x-cols", "a", "--y-col", "y",
                 "--out", str(tmp_path / "b")])
    assert code != 0 and "cannot read CSV" in capsys.readouterr().err


def test_evaluate_with_bad_bundle_fails(train_csv, tmp_path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    code = main(["evaluate", "--bundle", str(tmp_path / "empty"), "--data", str(train_csv),
                 "--y-col", "y"])
    assert code != 0 and "no manifest.json" in capsys.readouterr().err
