"""The central trial store against a real PostgreSQL server: migrations, idempotent upload,
read-back equal to the directory data set, concurrent uploaders, bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import psycopg
import pytest
from pgserver import PgServer

from bucketfill.client.store import TrialStore
from bucketfill.core import trialstore_pg as pg
from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialDataset, TrialRecord


def _exportable(log: Path) -> tuple[dict, list[TrialRecord]]:
    with TrialStore(log, readonly=True) as store:
        found = store.exportable()
    return found.manifest, found.records


def _count(url: str, table: str = "bucketfill_trials") -> int:
    with psycopg.connect(url) as conn:
        return int(conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0])


def _same_record(a: TrialRecord, b: TrialRecord) -> None:
    assert a.seed == b.seed and a.drag_depth == b.drag_depth and a.fill_factor == b.fill_factor
    assert a.maps.dtype == b.maps.dtype and a.maps.shape == b.maps.shape
    assert np.array_equal(a.maps, b.maps) and np.array_equal(a.u, b.u)
    assert np.array_equal(a.drag_lengths, b.drag_lengths) and a.meta == b.meta


# -- URLs and rig names -------------------------------------------------------------------------


@pytest.mark.parametrize("url, what", [
    ("mysql://h/db", "starts with postgresql://"),
    ("postgresql://[::1/db", "malformed trial store URL"),
    ("postgresql://h/db?bogus=1", "invalid URI query parameter"),
    ("postgresql://h:port/db", "port 'port' is not a number"),
])
def test_malformed_url_is_refused_naming_what_is_wrong(url: str, what: str) -> None:
    with pytest.raises(pg.StoreError, match=what):
        pg.CentralStore(url)


def test_password_never_appears_in_messages() -> None:
    with pytest.raises(pg.StoreError) as err:
        pg.CentralStore("postgresql://u:s3cret@h:notaport/db")
    assert "s3cret" not in err.value.message and "u:***@h" in err.value.message
    assert pg.redact("postgresql://u:s3cret@h/db") == "postgresql://u:***@h/db"
    assert pg.redact("postgresql://u@h/db?sslmode=require&password=s3cret&x=1") == \
        "postgresql://u@h/db?sslmode=require&password=***&x=1"


def test_unreachable_server_is_one_clear_error() -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(pg.StoreUnavailableError, match="cannot connect to the trial store"):
        pg.CentralStore(f"postgresql://nobody@127.0.0.1:{port}/db?connect_timeout=3")


def test_without_the_driver_a_store_url_names_the_fleet_extra(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "psycopg", None)  # import psycopg raises ImportError
    with pytest.raises(pg.StoreError, match=r"install the fleet extra \(pip install"):
        pg.CentralStore("postgresql://u@127.0.0.1:5432/db")
    with pytest.raises(InputError, match="is not a trial data set"):  # folders need no driver
        pg.open_trials(str(tmp_path))


@pytest.mark.parametrize("rig", ["", " rig", "a b", "-x", "x" * 129, "rig\n"])
def test_bad_rig_name_is_refused(rig: str) -> None:
    with pytest.raises(pg.StoreError, match="rig name"):
        pg.check_rig(rig)


def test_default_rig_name_is_valid() -> None:
    assert pg.check_rig(pg.default_rig())


# -- migrations ---------------------------------------------------------------------------------


def test_migrations_from_empty_apply_every_version_once(pg_url: str) -> None:
    with pg.CentralStore(pg_url, migrate=True) as store:
        assert store.schema_version() == pg.SCHEMA_VERSION
        assert store.applied() == {m.version: m.sha256 for m in pg.MIGRATIONS}
    with psycopg.connect(pg_url) as conn:
        rows = conn.execute("SELECT version, name FROM bucketfill_schema "
                            "ORDER BY version").fetchall()
        tables = {r[0] for r in conn.execute(
            "SELECT tablename FROM pg_tables WHERE schemaname = 'public'")}
    assert rows == [(m.version, m.name) for m in pg.MIGRATIONS]
    assert {"bucketfill_kind", "bucketfill_manifests", "bucketfill_trials",
            "bucketfill_uploads", "bucketfill_schema"} <= tables


def test_migrations_re_applied_change_nothing(pg_url: str) -> None:
    with pg.CentralStore(pg_url, migrate=True) as store:
        assert store.migrate() == []
    with pg.CentralStore(pg_url, migrate=True) as store:
        assert store.migrate() == []
    assert _count(pg_url, "bucketfill_schema") == len(pg.MIGRATIONS)


def test_a_store_at_version_1_is_migrated_keeping_its_trials(pg_url: str,
                                                              rig_logs: dict[str, Path]) -> None:
    manifest, records = _exportable(rig_logs["rig-a"])
    with psycopg.connect(pg_url, autocommit=True) as conn:  # a store written by version 1
        conn.execute(pg._SCHEMA_TABLE)
        conn.execute(pg.MIGRATIONS[0].sql)
        conn.execute("INSERT INTO bucketfill_schema (version, name, sha256) VALUES (1, %s, %s)",
                     (pg.MIGRATIONS[0].name, pg.MIGRATIONS[0].sha256))
    with pytest.raises(pg.StoreSchemaError, match="schema version 1, this bucketfill reads"):
        pg.CentralStore(pg_url)  # a reader never migrates
    with pg.CentralStore(pg_url, migrate=True) as store:
        assert store.schema_version() == 2
        assert store.upload("rig-a", manifest, records).written == len(records)


def test_one_database_holds_a_store_per_schema(pg_url: str, rig_logs: dict[str, Path]) -> None:
    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute("CREATE SCHEMA fleet_b")
    url_b = pg_url + "?options=-csearch_path%3Dfleet_b"
    with pg.CentralStore(pg_url, migrate=True) as store:
        store.upload("rig-a", *_exportable(rig_logs["rig-a"]))
    with pg.CentralStore(url_b, migrate=True) as store:
        store.upload("rig-b", *_exportable(rig_logs["rig-b"]))
    assert [o[0] for o in pg.StoreDataset(pg_url).origins] == ["rig-a"] * 4
    assert [o[0] for o in pg.StoreDataset(url_b).origins] == ["rig-b"] * 3
    assert _count(pg_url, "fleet_b.bucketfill_trials") == 3


def test_reading_a_database_without_a_store_says_so(pg_url: str) -> None:
    with pytest.raises(pg.StoreSchemaError, match="holds no bucketfill trial store"):
        pg.CentralStore(pg_url)


def test_a_newer_schema_version_is_refused_and_left_alone(pg_url: str) -> None:
    pg.CentralStore(pg_url, migrate=True).close()
    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute("INSERT INTO bucketfill_schema (version, name, sha256) VALUES "
                     "(99, 'future', 'x')")
    for migrate in (False, True):
        with pytest.raises(pg.StoreSchemaError, match="version 99, newer than this"):
            pg.CentralStore(pg_url, migrate=migrate)
    assert _count(pg_url, "bucketfill_schema") == len(pg.MIGRATIONS) + 1


def test_a_migration_recorded_with_other_sql_is_refused(pg_url: str) -> None:
    pg.CentralStore(pg_url, migrate=True).close()
    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute("UPDATE bucketfill_schema SET sha256 = 'other' WHERE version = 1")
    with pytest.raises(pg.StoreSchemaError, match=r"migration 1 .* other SQL"):
        pg.CentralStore(pg_url, migrate=True)


def test_concurrent_first_uploaders_migrate_once(pg_url: str) -> None:
    code = ("import sys; from bucketfill.core import trialstore_pg as pg; "
            "pg.CentralStore(sys.argv[1], migrate=True).close()")
    procs = [subprocess.Popen([sys.executable, "-c", code, pg_url], stderr=subprocess.PIPE,
                              text=True) for _ in range(4)]
    errors = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, errors
    assert _count(pg_url, "bucketfill_schema") == len(pg.MIGRATIONS)


# -- upload and read-back -----------------------------------------------------------------------


def test_upload_then_read_back_equals_the_directory_export(pg_url: str, tmp_path: Path,
                                                          rig_logs: dict[str, Path]) -> None:
    log = rig_logs["rig-a"]
    with TrialStore(log, readonly=True) as store:
        store.export(tmp_path / "ds")
    disk = TrialDataset(tmp_path / "ds")
    manifest, records = _exportable(log)
    with pg.CentralStore(pg_url, migrate=True) as store:
        res = store.upload("rig-a", manifest, records, source=str(log))
    assert (res.written, res.present) == (len(records), 0) and len(res.ids) == len(records)
    back = pg.StoreDataset(pg_url)
    assert back.manifest == disk.manifest
    assert len(back) == len(disk) == 4 and back.map_shape == disk.map_shape
    assert back.origins == [("rig-a", r.trial_id) for r in disk]
    for a, b in zip(back, disk, strict=True):
        _same_record(a, b)
    for x, y in zip(back.to_scoop_data(), disk.to_scoop_data(), strict=True):
        assert np.array_equal(x, y)
    assert np.array_equal(back.all_maps(), disk.all_maps())
    _same_record(back[2], disk[2])


def test_re_uploading_the_same_log_adds_nothing(pg_url: str, rig_logs: dict[str, Path]) -> None:
    manifest, records = _exportable(rig_logs["rig-b"])
    with pg.CentralStore(pg_url, migrate=True) as store:
        first = store.upload("rig-b", manifest, records)
        again = store.upload("rig-b", manifest, records)
        moved = [TrialRecord(**{**r.__dict__, "meta": {**r.meta, "log": "/elsewhere"}})
                 for r in records]
        third = store.upload("rig-b", manifest, moved)  # the log read from another path
    assert (first.written, again.written, again.present) == (3, 0, 3)
    assert (third.written, third.present) == (0, 3)
    assert _count(pg_url) == 3 and _count(pg_url, "bucketfill_uploads") == 3


def test_an_upload_adding_new_trials_writes_only_those(pg_url: str,
                                                       rig_logs: dict[str, Path]) -> None:
    manifest, records = _exportable(rig_logs["rig-a"])
    with pg.CentralStore(pg_url, migrate=True) as store:
        assert store.upload("rig-a", manifest, records[:2]).written == 2
        res = store.upload("rig-a", manifest, records)
    assert (res.written, res.present) == (2, 2)
    assert [k[2] for k in pg.CentralStore(pg_url).trial_keys()] == [r.trial_id for r in records]


def test_another_log_under_the_same_rig_name_is_refused_whole(
        pg_url: str, rig_logs: dict[str, Path]) -> None:
    man_a, recs_a = _exportable(rig_logs["rig-a"])
    man_b, recs_b = _exportable(rig_logs["rig-b"])
    with pg.CentralStore(pg_url, migrate=True) as store:
        store.upload("rig-a", man_a, recs_a[:1])
        with pytest.raises(pg.UploadConflictError, match="trial 1 of rig rig-a is already"):
            store.upload("rig-a", man_b, recs_b)
        assert store.upload("rig-b", man_b, recs_b).written == 3
    assert _count(pg_url) == 4 and _count(pg_url, "bucketfill_uploads") == 2


def test_rigs_of_one_kind_share_a_store_and_read_back_with_a_fleet_manifest(
        pg_url: str, rig_logs: dict[str, Path]) -> None:
    with pg.CentralStore(pg_url, migrate=True) as store:
        for rig, log in rig_logs.items():
            store.upload(rig, *_exportable(log))
        only_b = store.dataset(rigs=["rig-b"])
    ds = pg.StoreDataset(pg_url)
    assert len(ds) == 10 and [o[0] for o in ds.origins] == ["rig-a"] * 4 + ["rig-b"] * 3 + \
        ["rig-c"] * 3
    assert [r.trial_id for r in ds] == ds.ids and len(set(ds.ids)) == 10
    man_a, _ = _exportable(rig_logs["rig-a"])
    assert ds.manifest["seed"] is None and ds.manifest["fleet"]["manifests"] == 3
    assert [r["seed"] for r in ds.manifest["fleet"]["rigs"]] == [1, 2, 3]
    for key in (*pg.KIND_KEYS, "world"):
        assert ds.manifest[key] == man_a[key]  # the simulated worlds differ only in their seed
    assert len(only_b) == 3 and only_b.manifest == _exportable(rig_logs["rig-b"])[0]


def test_another_rig_kind_is_refused(pg_url: str, rig_logs: dict[str, Path]) -> None:
    manifest, records = _exportable(rig_logs["rig-a"])
    other = {**manifest, "drag_step": manifest["drag_step"] * 2}
    soil = {**manifest, "world": {**manifest["world"], "density": 1700.0}}
    with pg.CentralStore(pg_url, migrate=True) as store:
        store.upload("rig-a", manifest, records[:1])
        with pytest.raises(pg.UploadConflictError, match=r"another rig kind .* in drag_step"):
            store.upload("rig-z", other, records[1:])
        with pytest.raises(pg.UploadConflictError, match=r"differ in world\.density\)"):
            store.upload("rig-y", soil, records[1:])
        notes = {**manifest, "world": {**manifest["world"], "host": "10.0.0.7"}}
        assert store.upload("rig-x", notes, records[1:]).written == 3  # notes may differ
    assert _count(pg_url) == 4


def test_an_implausible_record_is_refused_before_anything_is_stored(
        pg_url: str, rig_logs: dict[str, Path]) -> None:
    manifest, records = _exportable(rig_logs["rig-a"])
    bad = TrialRecord(**{**records[1].__dict__, "u": np.array([9.0, 0.0, 0.0])})
    with pg.CentralStore(pg_url, migrate=True) as store:
        with pytest.raises(InputError, match=r"trial .* implausible values: scoop action"):
            store.upload("rig-a", manifest, [records[0], bad])
        with pytest.raises(InputError, match="appears twice"):
            store.upload("rig-a", manifest, [records[0], records[0]])
        with pytest.raises(InputError, match="manifest lacks"):
            store.upload("rig-a", {"world": {}}, records)
    assert _count(pg_url) == 0


# -- damage -------------------------------------------------------------------------------------


@pytest.mark.parametrize("change", [
    "fill_factor = fill_factor + 1e-9",
    "maps = overlay(maps placing '\\xff' from 9 for 1)",
    "maps = substring(maps from 1 for 16)",
    "meta = '{\"log\": \"forged\"}'",
    "u[2] = 0.001",
])
def test_a_damaged_row_is_named_when_read_and_left_as_it_is(
        pg_url: str, rig_logs: dict[str, Path], change: str) -> None:
    manifest, records = _exportable(rig_logs["rig-a"])
    with pg.CentralStore(pg_url, migrate=True) as store:
        ids = store.upload("rig-a", manifest, records).ids
    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute(f"UPDATE bucketfill_trials SET {change} WHERE id = %s", (ids[1],))
        before = conn.execute("SELECT maps, meta, fill_factor FROM bucketfill_trials "
                              "ORDER BY id").fetchall()
    ds = pg.StoreDataset(pg_url)
    with pytest.raises(pg.DamagedStoreError,
                       match=f"trial {ids[1]} \\(rig rig-a, trial {records[1].trial_id}\\)"):
        list(ds)
    _same_record(ds[0], records[0])  # the sound trials still read
    with psycopg.connect(pg_url) as conn:
        assert conn.execute("SELECT maps, meta, fill_factor FROM bucketfill_trials "
                            "ORDER BY id").fetchall() == before


def test_an_empty_store_gives_no_data_set(pg_url: str) -> None:
    pg.CentralStore(pg_url, migrate=True).close()
    with pytest.raises(InputError, match="holds no trials"):
        pg.StoreDataset(pg_url)


def test_a_lost_connection_during_an_upload_stores_nothing(
        pg_url: str, pg_server: PgServer, rig_logs: dict[str, Path],
        monkeypatch: pytest.MonkeyPatch) -> None:
    manifest, records = _exportable(rig_logs["rig-a"])
    store = pg.CentralStore(pg_url, migrate=True)
    pid = store.conn.info.backend_pid
    crc, calls = pg._row_crc, []

    def crc_then_kill(*args: object) -> str:  # the server ends the session mid-upload
        calls.append(1)
        if len(calls) == 3:
            with psycopg.connect(pg_server.url(), autocommit=True) as admin:
                admin.execute("SELECT pg_terminate_backend(%s)", (pid,))
        return crc(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(pg, "_row_crc", crc_then_kill)
    try:
        with pytest.raises(pg.StoreUnavailableError, match="nothing of it was stored"):
            store.upload("rig-a", manifest, records)
    finally:
        store.close()
    monkeypatch.setattr(pg, "_row_crc", crc)
    assert len(calls) == 3 and _count(pg_url) == 0
    assert _count(pg_url, "bucketfill_uploads") == 0
    with pg.CentralStore(pg_url, migrate=True) as again:
        assert again.upload("rig-a", manifest, records).written == len(records)
