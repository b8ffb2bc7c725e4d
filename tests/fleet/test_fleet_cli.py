"""``bucketfill-edge export --out postgresql://...`` and ``bucketfill train --data
postgresql://...`` against a real PostgreSQL server: one-line errors, idempotent uploads,
several rigs uploading at once from their own processes, and training from the store on
exactly the data of the directory path."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import psycopg
import pytest

from bucketfill.cli import main as cli_main
from bucketfill.client.cli import main as edge_main
from bucketfill.core import trialstore_pg as pg
from bucketfill.core.trials import TrialDataset


def _run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str], list[str]]:
    capsys.readouterr()
    rc = edge_main(args)
    out, err = capsys.readouterr()
    return rc, out.strip().splitlines(), [e for e in err.splitlines() if e.strip()]


def test_export_uploads_a_log_once_and_a_re_export_adds_nothing(
        pg_url: str, rig_logs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["export", "--log", str(rig_logs["rig-a"]), "--out", pg_url, "--rig", "site1/ex-7"]
    rc, out, err = _run(argv, capsys)
    assert (rc, err) == (0, [])
    assert out == [f"4 trials uploaded to {pg_url} as rig site1/ex-7, 0 already there, 0 skipped"]
    rc, out, _ = _run(argv, capsys)
    assert rc == 0 and out[0].startswith("0 trials uploaded") and "4 already there" in out[0]
    with psycopg.connect(pg_url) as conn:
        rows = conn.execute("SELECT rig, rig_trial_id FROM bucketfill_trials "
                            "ORDER BY id").fetchall()
        uploads = conn.execute("SELECT rig, source, written, present FROM bucketfill_uploads "
                               "ORDER BY id").fetchall()
    assert rows == [("site1/ex-7", i) for i in (1, 2, 3, 4)]
    src = str(rig_logs["rig-a"].resolve())
    assert uploads == [("site1/ex-7", src, 4, 0), ("site1/ex-7", src, 0, 4)]


def test_export_without_rig_names_the_host(pg_url: str, rig_logs: dict[str, Path],
                                           capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(["export", "--log", str(rig_logs["rig-b"]), "--out", pg_url], capsys)
    assert rc == 0 and f"as rig {pg.default_rig()}," in out[0]


@pytest.mark.parametrize("out, message", [
    ("postgresql://h:x/db", "error (store): malformed trial store URL 'postgresql://h:x/db': "
                            "port 'x' is not a number in 1-65535"),
    ("postgresql://u:pw@127.0.0.1:1/db?connect_timeout=3",
     "error (store): cannot connect to the trial store postgresql://u:***@127.0.0.1:1/db"),
])
def test_a_bad_store_url_is_one_line_and_names_no_password(
        out: str, message: str, rig_logs: dict[str, Path],
        capsys: pytest.CaptureFixture[str]) -> None:
    rc, stdout, err = _run(["export", "--log", str(rig_logs["rig-a"]), "--out", out], capsys)
    assert rc == 2 and stdout == [] and len(err) == 1
    assert err[0].startswith(message) and ":pw@" not in err[0]


def test_a_bad_rig_name_or_rig_without_store_is_refused(
        pg_url: str, rig_logs: dict[str, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    log = str(rig_logs["rig-a"])
    rc, _, err = _run(["export", "--log", log, "--out", pg_url, "--rig", "two words"], capsys)
    assert rc == 2 and len(err) == 1 and err[0].startswith("error (rig): rig name must be")
    rc, _, err = _run(["export", "--log", log, "--out", str(tmp_path / "ds"), "--rig", "r1"],
                      capsys)
    assert rc == 2 and "give --out a postgresql:// URL" in err[0]
    assert not (tmp_path / "ds").exists()
    with psycopg.connect(pg_url) as conn:  # nothing was created in the database
        assert conn.execute("SELECT to_regclass('bucketfill_schema')").fetchone()[0] is None


def test_export_of_a_log_with_a_damaged_trial_uploads_the_rest_and_exits_3(
        pg_url: str, rig_logs: dict[str, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "log.sqlite"
    log.write_bytes(rig_logs["rig-c"].read_bytes())
    db = sqlite3.connect(log)
    db.execute("UPDATE steps SET duration_s = 99 WHERE trial_id = 2 AND idx = 0")
    db.commit()
    db.close()
    rc, out, err = _run(["export", "--log", str(log), "--out", pg_url, "--rig", "r"], capsys)
    assert rc == 3 and "2 trials uploaded" in out[0] and "1 damaged and skipped" in out[0]
    assert err[0].strip().startswith("damaged trial 2 skipped: step 0 of trial 2")
    assert [k[2] for k in pg.CentralStore(pg_url).trial_keys()] == [1, 3]


@pytest.mark.slow
def test_rigs_uploading_at_once_lose_and_duplicate_no_trial(
        pg_url: str, rig_logs: dict[str, Path]) -> None:
    """Six processes at once: each of the three rigs' logs uploaded twice, concurrently, to a
    store that does not exist yet (so they also race to migrate it)."""
    procs = [subprocess.Popen(
        [sys.executable, "-m", "bucketfill.client.cli", "export", "--log", str(log), "--out",
         pg_url, "--rig", rig], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for rig, log in [*rig_logs.items(), *rig_logs.items()]]
    results = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0] * 6, results
    with psycopg.connect(pg_url) as conn:
        keys = conn.execute("SELECT rig, rig_trial_id FROM bucketfill_trials").fetchall()
        per_upload = conn.execute("SELECT rig, written, present FROM bucketfill_uploads"
                                  ).fetchall()
        migrations = conn.execute("SELECT count(*) FROM bucketfill_schema").fetchone()[0]
    expected = {(rig, i) for rig, n in (("rig-a", 4), ("rig-b", 3), ("rig-c", 3))
                for i in range(1, n + 1)}
    assert len(keys) == len(expected) == 10 and set(keys) == expected
    assert migrations == len(pg.MIGRATIONS)
    for rig, n in (("rig-a", 4), ("rig-b", 3), ("rig-c", 3)):  # one wrote all, one found all
        assert sorted((w, p) for r, w, p in per_upload if r == rig) == [(0, n), (n, 0)]
    ds = pg.StoreDataset(pg_url)
    for rig in rig_logs:  # one upload's trials keep the log's order
        in_store = [rt for (r, rt) in ds.origins if r == rig]
        assert in_store == sorted(in_store)


@pytest.mark.slow
def test_train_from_the_store_uses_exactly_the_data_of_the_directory(
        pg_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "rig.sqlite"
    assert edge_main(["collect", "--trials", "12", "--seed", "7", "--log", str(log),
                      "--max-steps", "3", "--no-progress"]) == 0
    assert edge_main(["export", "--log", str(log), "--out", str(tmp_path / "ds")]) == 0
    assert edge_main(["export", "--log", str(log), "--out", pg_url, "--rig", "r1"]) == 0
    assert len(TrialDataset(tmp_path / "ds")) == 12
    manifests = {}
    for name, data in (("disk", str(tmp_path / "ds")), ("store", pg_url)):
        capsys.readouterr()
        assert cli_main(["train", "--data", data, "--out", str(tmp_path / name),
                         "--fill-points", "30", "--soil-points", "60", "--holdout", "0.25",
                         "--model", "homoscedastic"]) == 0
        payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        manifests[name] = json.loads((Path(payload["bundle"]) / "manifest.json").read_text())
    disk, store = manifests["disk"], manifests["store"]
    assert store["training"]["data_hash"] == disk["training"]["data_hash"]
    assert store["training"]["data_dir"] == pg_url
    for key in ("n_trials", "n_train_trials", "n_holdout_trials"):
        assert store["training"][key] == disk["training"][key]
    rig_keys = [k for k in ("world", "rig", "dataset", "action_bounds", "drag_step",
                            "depth_map_shape") if k in disk]
    assert rig_keys and all(store[k] == disk[k] for k in rig_keys)
    for part in ("fill", "soil"):
        a, b = store["metrics"][part], disk["metrics"][part]
        if part == "soil":
            a, b = a["pc1"], b["pc1"]
        assert (a["nmse"], a["nlpd"], a["n_train"]) == (b["nmse"], b["nlpd"], b["n_train"])


def test_train_from_a_database_without_a_store_is_one_line(
        pg_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    rc = cli_main(["train", "--data", pg_url, "--out", str(tmp_path / "b")])
    err = [e for e in capsys.readouterr().err.splitlines() if e.strip()]
    assert rc != 0 and len(err) == 1 and "holds no bucketfill trial store" in err[0]
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_train_from_a_store_of_several_rigs_writes_a_bundle_set_that_loads(
        pg_url: str, rig_logs: dict[str, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    from bucketfill.models.bundleset import ControllerBundle

    for rig, log in rig_logs.items():
        assert edge_main(["export", "--log", str(log), "--out", pg_url, "--rig", rig]) == 0
    capsys.readouterr()
    assert cli_main(["train", "--data", pg_url, "--out", str(tmp_path), "--fill-points", "8",
                     "--soil-points", "20", "--holdout", "0.2", "--model", "homoscedastic"]) == 0
    payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    bundle = ControllerBundle.load(payload["bundle"])
    assert bundle.manifest["training"]["n_trials"] == 10
    assert bundle.manifest["training"]["n_holdout_trials"] == 2
    man = pg.StoreDataset(pg_url).manifest  # the bundle's rig is the store's rig kind
    assert bundle.drag_step == man["drag_step"]
    assert np.array_equal(bundle.action_bounds, np.asarray(man["scoop_box"]))
