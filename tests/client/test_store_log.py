"""The SQLite trial log: durability, round trips, bad input."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bucketfill.client.store import SCHEMA_VERSION, DamagedLogError, LogInUseError, TrialStore
from bucketfill.core.errors import InputError


def _trial(store: TrialStore) -> int:
    return store.begin_trial(config={"robot": "sim"}, target=0.65, model_name="vhgpr",
                             model_version="2024-01-01")


def test_new_log_uses_wal_mode_and_records_its_schema_version(tmp_path: Path) -> None:
    path = tmp_path / "log.db"
    TrialStore(path).close()
    db = sqlite3.connect(path)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION


def test_step_round_trip_keeps_depth_map_action_and_decision(tmp_path: Path) -> None:
    dm = np.arange(12, dtype=float).reshape(3, 4) / 7.0
    decision = {"decision": "drag", "scoop_cost": 0.012, "drag_options": [{"length": 0.05,
                                                                           "cost": 0.01}]}
    with TrialStore(tmp_path / "log.db") as store:
        tid = _trial(store)
        assert store.add_step(tid, "observe", depth_map=dm, duration_s=0.03) == 0
        assert store.add_step(tid, "decide", decision=decision, duration_s=0.2) == 1
        assert store.add_step(tid, "scoop", action=np.array([0.05, 0.2, 0.1])) == 2
        steps = store.steps(tid)
    assert [s.kind for s in steps] == ["observe", "decide", "scoop"]
    assert steps[0].depth_map is not None and steps[0].depth_map.dtype == np.float32
    np.testing.assert_allclose(steps[0].depth_map, dm.astype(np.float32))
    assert steps[1].decision == decision
    assert steps[2].action == [0.05, 0.2, 0.1]
    assert steps[0].duration_s == 0.03


def test_ended_trial_keeps_status_outcome_and_faults(tmp_path: Path) -> None:
    with TrialStore(tmp_path / "log.db") as store:
        tid = _trial(store)
        store.add_fault(tid, "service timeout at step 3")
        store.end_trial(tid, "degraded", fill_factor=0.61, faults=["fallback: heuristic"])
        row = store.trial(tid)
    assert row.status == "degraded" and row.fill_factor == 0.61
    assert row.faults == ["service timeout at step 3", "fallback: heuristic"]
    assert row.config == {"robot": "sim"} and row.model_version == "2024-01-01"
    assert row.ended_at is not None and row.ended_at >= row.started_at


def test_ended_trial_refuses_more_steps(tmp_path: Path) -> None:
    with TrialStore(tmp_path / "log.db") as store:
        tid = _trial(store)
        store.end_trial(tid, "ok", fill_factor=0.6)
        with pytest.raises(InputError, match="has ended"):
            store.add_step(tid, "observe")


def test_unknown_step_kind_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    with TrialStore(tmp_path / "log.db") as store:
        tid = _trial(store)
        with pytest.raises(InputError, match="kind"):
            store.add_step(tid, "dig")
        assert store.steps(tid) == []


def test_non_finite_depth_map_is_refused(tmp_path: Path) -> None:
    with TrialStore(tmp_path / "log.db") as store:
        tid = _trial(store)
        with pytest.raises(InputError, match="depth_map"):
            store.add_step(tid, "observe", depth_map=np.array([[0.1, np.nan]]))


def test_target_out_of_range_is_refused(tmp_path: Path) -> None:
    with TrialStore(tmp_path / "log.db") as store, pytest.raises(InputError, match="target"):
        store.begin_trial(config={}, target=-0.1)


def test_bad_status_is_refused(tmp_path: Path) -> None:
    with TrialStore(tmp_path / "log.db") as store:
        tid = _trial(store)
        with pytest.raises(InputError, match="status"):
            store.end_trial(tid, "finished")
        assert store.trial(tid).status == "running"


def test_a_file_that_is_not_a_trial_log_is_refused_and_left_intact(tmp_path: Path) -> None:
    path = tmp_path / "notes.db"
    path.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(InputError, match="not a trial log"):
        TrialStore(path)
    assert path.read_bytes() == b"this is not sqlite" * 100


def test_a_log_of_another_schema_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "log.db"
    TrialStore(path).close()
    db = sqlite3.connect(path)
    db.execute("PRAGMA user_version=99")
    db.commit()
    db.close()
    with pytest.raises(InputError, match="schema version"):
        TrialStore(path)


def test_close_interrupted_marks_running_trials_aborted(tmp_path: Path) -> None:
    with TrialStore(tmp_path / "log.db") as store:
        done = _trial(store)
        store.end_trial(done, "ok", fill_factor=0.5)
        left = _trial(store)
        assert store.close_interrupted() == [left]
        assert store.trial(left).status == "aborted"
        assert store.trial(left).faults[-1].startswith("interrupted")
        assert store.trial(done).status == "ok"


_CHILD = textwrap.dedent(
    """
    import sys, numpy as np
    from bucketfill.client.store import TrialStore
    store = TrialStore(sys.argv[1])
    tid = store.begin_trial(config={"n": 1}, target=0.65)
    i = 0
    while True:
        dm = np.full((8, 10), float(i), dtype=np.float32)
        idx = store.add_step(tid, "observe" if i % 2 == 0 else "drag", depth_map=dm,
                             action=[0.01 * i], data={"i": i})
        print(idx, flush=True)
        i += 1
    """
)


def test_client_killed_mid_trial_leaves_every_completed_step_and_reopens(tmp_path: Path) -> None:
    path = tmp_path / "log.db"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout is not None
    done = []
    for line in proc.stdout:
        done.append(int(line))
        if len(done) == 25:
            os.kill(proc.pid, signal.SIGKILL)
            break
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    with TrialStore(path) as store:
        assert store.integrity_ok()
        (trial,) = store.trials()
        assert trial.status == "running"
        steps = store.steps(trial.id)
        # Every step reported as committed is there, intact; at most the one in flight is not.
        assert len(steps) >= len(done)
        assert [s.index for s in steps] == list(range(len(steps)))
        for s in steps:
            assert s.data == {"i": s.index}
            assert s.depth_map is not None and float(s.depth_map[3, 4]) == float(s.index)
            assert s.action == [pytest.approx(0.01 * s.index)]
        # And it takes writes again.
        assert store.close_interrupted() == [trial.id]
    assert json.loads(json.dumps(done)) == list(range(len(done)))


# --------------------------------------------------------------------------------------------
# One writer per log; readers beside it


def test_a_second_writer_is_refused_at_once_and_the_first_keeps_writing(tmp_path: Path) -> None:
    path = tmp_path / "log.db"
    with TrialStore(path) as first:
        tid = _trial(first)
        with pytest.raises(LogInUseError, match=f"in use by another client \\(pid {os.getpid()}"):
            TrialStore(path)
        first.add_step(tid, "observe", depth_map=np.zeros((2, 3)))
        first.end_trial(tid, "ok", fill_factor=0.5)
        assert first.trial(tid).status == "ok"
    with TrialStore(path) as again:  # closing released the lock
        assert [t.status for t in again.trials()] == ["ok"]


_HOLDER = textwrap.dedent(
    """
    import sys, time
    from bucketfill.client.store import TrialStore
    store = TrialStore(sys.argv[1])
    tid = store.begin_trial(config={}, target=0.65)
    print(tid, flush=True)
    time.sleep(600)
    """
)


def test_a_crashed_writer_leaves_the_log_unlocked(tmp_path: Path) -> None:
    path = tmp_path / "log.db"
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(path)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "1"
        with pytest.raises(LogInUseError, match=f"pid {proc.pid} "):
            TrialStore(path)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    with TrialStore(path) as store:
        assert store.close_interrupted() == [1]


def test_a_reader_sees_the_committed_trials_while_a_writer_runs_and_writes_nothing(
        tmp_path: Path) -> None:
    path = tmp_path / "log.db"
    with TrialStore(path) as writer:
        done = _trial(writer)
        writer.end_trial(done, "ok", fill_factor=0.5)
        live = _trial(writer)
        with TrialStore(path, readonly=True) as reader:
            assert [(t.id, t.status) for t in reader.trials()] == [(done, "ok"),
                                                                   (live, "running")]
            with pytest.raises(InputError, match="read-only"):
                reader.add_fault(live, "a reader must not write")
            with pytest.raises(InputError, match="read-only"):
                reader.close_interrupted()
        writer.add_step(live, "observe")
        assert writer.trial(live).faults == []


def test_a_reader_needs_an_existing_log(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        TrialStore(tmp_path / "none.db", readonly=True)
    assert not (tmp_path / "none.db").exists()


# --------------------------------------------------------------------------------------------
# Row digests


def test_a_changed_value_is_reported_as_damage_on_read(tmp_path: Path) -> None:
    path = tmp_path / "log.db"
    with TrialStore(path) as store:
        tid = _trial(store)
        store.add_step(tid, "observe", depth_map=np.full((3, 4), 0.02))
        store.end_trial(tid, "ok", fill_factor=0.61)
    db = sqlite3.connect(path)
    db.execute("UPDATE trials SET fill_factor=0.99 WHERE id=?", (tid,))
    blob = bytearray(db.execute("SELECT depth_map FROM steps").fetchone()[0])
    blob[5] ^= 0x40
    db.execute("UPDATE steps SET depth_map=?", (bytes(blob),))
    db.commit()
    db.close()
    with TrialStore(path, readonly=True) as store:
        with pytest.raises(DamagedLogError, match=f"trial {tid} of trial log .* is damaged"):
            store.trial(tid)
        with pytest.raises(DamagedLogError, match=f"step 0 of trial {tid}"):
            list(store.iter_steps(tid))
        assert [t for t, _ in store.check()] == [tid]


def test_a_damaged_running_trial_is_left_alone_by_close_interrupted(tmp_path: Path) -> None:
    path = tmp_path / "log.db"
    with TrialStore(path) as store:
        bad, good = _trial(store), _trial(store)
    db = sqlite3.connect(path)
    db.execute("UPDATE trials SET target=0.7 WHERE id=?", (bad,))
    db.commit()
    db.close()
    with TrialStore(path) as store:
        assert store.close_interrupted() == [good]
        assert store.trial(good).status == "aborted"


_SCHEMA_1 = """
CREATE TABLE trials (id INTEGER PRIMARY KEY AUTOINCREMENT, started_at REAL NOT NULL,
    ended_at REAL, config TEXT NOT NULL, target REAL NOT NULL, model_name TEXT,
    model_version TEXT, status TEXT NOT NULL, fill_factor REAL, faults TEXT NOT NULL DEFAULT '[]');
CREATE TABLE steps (trial_id INTEGER NOT NULL REFERENCES trials(id), idx INTEGER NOT NULL,
    kind TEXT NOT NULL, started_at REAL NOT NULL, duration_s REAL, depth_map BLOB,
    depth_rows INTEGER, depth_cols INTEGER, action TEXT, decision TEXT, data TEXT,
    PRIMARY KEY (trial_id, idx));
INSERT INTO trials VALUES (1, 10.0, 20.0, '{"robot": "sim"}', 0.65, NULL, NULL, 'ok', 0.6,
    '["a fault"]');
INSERT INTO steps VALUES (1, 0, 'drag', 11.0, 0.5, NULL, NULL, NULL, '[0.03]', NULL, NULL);
PRAGMA user_version=1;
"""


def test_a_schema_1_log_is_upgraded_by_a_writer_and_keeps_its_trials(tmp_path: Path) -> None:
    path = tmp_path / "old.db"
    db = sqlite3.connect(path)
    db.executescript(_SCHEMA_1)
    db.close()
    with pytest.raises(InputError, match="schema version 1"):
        TrialStore(path, readonly=True)
    with TrialStore(path) as store:
        (trial,) = store.trials()
        assert (trial.status, trial.fill_factor, trial.faults) == ("ok", 0.6, ["a fault"])
        assert [(s.kind, s.action) for s in store.steps(1)] == [("drag", [0.03])]
        tid = _trial(store)
    with TrialStore(path, readonly=True) as store:
        assert [t.id for t in store.trials()] == [1, tid] and store.check() == []
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
