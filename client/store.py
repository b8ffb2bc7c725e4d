"""The trial log: a durable SQLite store of every trial the edge client runs.

One file, stdlib :mod:`sqlite3`, in WAL mode. Every call that writes
(:meth:`TrialStore.begin_trial`, :meth:`TrialStore.add_step`, :meth:`TrialStore.add_fault`,
:meth:`TrialStore.end_trial`) is one transaction, committed before it returns, so a crash at any
point loses at most the step in flight; the file reopens cleanly (SQLite rolls back a torn
transaction from the WAL on open).

Durability choice: ``synchronous=FULL``. In WAL mode ``NORMAL`` already survives a *process* crash
(SIGKILL), but a committed step may vanish on *power loss* (the last commits are not yet fsynced).
On the rig power loss is a real fault (an emergency stop may cut the cell's power) and a step
costs far more time on the arm (seconds) than one fsync (milliseconds), so the log fsyncs every
commit.

Schema (version :data:`SCHEMA_VERSION`, stored in ``PRAGMA user_version``):

- ``trials``: ``id``, ``started_at``/``ended_at`` (Unix seconds), ``config`` (JSON object),
  ``target`` (fill factor, fraction), ``model_name``, ``model_version``, ``status`` in
  ``running | ok | aborted | degraded`` (``running`` until :meth:`TrialStore.end_trial`),
  ``fill_factor`` (outcome, fraction, or NULL), ``faults`` (JSON list of strings).
- ``steps``: ``(trial_id, idx)`` key, ``kind`` in :data:`STEP_KINDS`, ``started_at`` (Unix s),
  ``duration_s``, ``depth_map`` (float32 C-order blob) with ``depth_rows``/``depth_cols``,
  ``action`` (JSON list of floats), ``decision`` (JSON object: the service's decision with its
  costs), ``data`` (JSON object: anything else, e.g. ``{"mass_kg": ...}`` for a weighing).

Both tables end in ``crc``: a BLAKE2b digest (16 bytes, hex) of the row's other columns, written
in the same transaction as the row and verified whenever the row is read
(:class:`DamagedLogError` names the trial and step that do not match). SQLite checks its page
structure but not the bytes of a row; the digest catches a damaged depth map, number or JSON
text that SQLite would hand back silently. A log of schema version 1 (no digests) is upgraded
when a writer opens it: its rows get their digests as they are then.

One writer per log: a writing :class:`TrialStore` holds an exclusive ``flock`` on the sidecar
file ``<log>.lock`` (its text names the holder's pid and host) from open to close. A second
writer is refused at once (:class:`LogInUseError`); the kernel drops the lock when the holder's
process ends in any way, so a crash never leaves the log locked. The lock file itself stays.
Readers (``TrialStore(path, readonly=True)``: the export) take no lock and open the file
read-only; WAL mode lets them read every committed trial while the writer runs.

Export (:meth:`TrialStore.export`, ``bucketfill-edge export``) turns the finished trials into the
training data set of :mod:`bucketfill.core.trials`, so trials from the rig retrain the models.
A trial whose rows are damaged (digest mismatch, unreadable page) or whose values are implausible
for its rig (:func:`bucketfill.core.trials.implausible_values`) is reported in
:attr:`ExportResult.damaged` and skipped; the others are exported.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import socket
import sqlite3
import struct
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialRecord, TrialWriter, implausible_values

try:
    import fcntl
except ImportError:  # pragma: no cover - the edge client runs on Linux
    fcntl = None  # type: ignore[assignment]

SCHEMA_VERSION = 2
STEP_KINDS = ("penetrate", "observe", "decide", "drag", "scoop", "weigh")
TRIAL_STATUSES = ("running", "ok", "aborted", "degraded")
FINAL_STATUSES = ("ok", "aborted", "degraded")

_SCHEMA = """
CREATE TABLE trials (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    started_at    REAL NOT NULL,
    ended_at      REAL,
    config        TEXT NOT NULL,
    target        REAL NOT NULL,
    model_name    TEXT,
    model_version TEXT,
    status        TEXT NOT NULL CHECK (status IN ('running', 'ok', 'aborted', 'degraded')),
    fill_factor   REAL,
    faults        TEXT NOT NULL DEFAULT '[]',
    crc           TEXT NOT NULL
);
CREATE TABLE steps (
    trial_id    INTEGER NOT NULL REFERENCES trials(id),
    idx         INTEGER NOT NULL,
    kind        TEXT NOT NULL
                CHECK (kind IN ('penetrate', 'observe', 'decide', 'drag', 'scoop', 'weigh')),
    started_at  REAL NOT NULL,
    duration_s  REAL,
    depth_map   BLOB,
    depth_rows  INTEGER,
    depth_cols  INTEGER,
    action      TEXT,
    decision    TEXT,
    data        TEXT,
    crc         TEXT NOT NULL,
    PRIMARY KEY (trial_id, idx)
);
"""

#: The columns of each table in digest order, with their SQLite type (I, R, T, B).
_TRIAL_COLS = (("id", "I"), ("started_at", "R"), ("ended_at", "R"), ("config", "T"),
               ("target", "R"), ("model_name", "T"), ("model_version", "T"), ("status", "T"),
               ("fill_factor", "R"), ("faults", "T"))
_STEP_COLS = (("trial_id", "I"), ("idx", "I"), ("kind", "T"), ("started_at", "R"),
              ("duration_s", "R"), ("depth_map", "B"), ("depth_rows", "I"), ("depth_cols", "I"),
              ("action", "T"), ("decision", "T"), ("data", "T"))
_TRIAL_SELECT = ", ".join(c for c, _ in _TRIAL_COLS)
_STEP_SELECT = ", ".join(c for c, _ in _STEP_COLS)


class DamagedLogError(InputError):
    """A stored row does not match its digest, or SQLite cannot read the log's pages."""


class LogInUseError(InputError):
    """Another client holds the log's writer lock."""


def _row_digest(table: str, cols: Sequence[tuple[str, str]], row: Sequence[Any]) -> str:
    """The digest of one row: BLAKE2b-128 over its values, each tagged with its type and length
    (REAL as IEEE double, INTEGER as decimal text, TEXT as UTF-8, BLOB as is). A value of
    another type than its column's raises TypeError or ValueError (a damaged row)."""
    h = hashlib.blake2b(table.encode(), digest_size=16)
    for (_, kind), v in zip(cols, row, strict=True):
        if v is None:
            raw, tag = b"", b"N"
        elif kind == "I":
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"not an integer: {v!r}")
            raw, tag = str(v).encode(), b"I"
        elif kind == "R":
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise TypeError(f"not a number: {v!r}")
            raw, tag = struct.pack("<d", float(v)), b"R"
        elif kind == "T":
            if not isinstance(v, str):
                raise TypeError(f"not text: {v!r}")
            raw, tag = v.encode("utf-8", "surrogatepass"), b"T"
        else:
            if not isinstance(v, bytes):
                raise TypeError(f"not a blob: {type(v).__name__}")
            raw, tag = v, b"B"
        h.update(tag + struct.pack("<Q", len(raw)) + raw)
    return h.hexdigest()


class _WriterLock:
    """The exclusive ``flock`` on ``<log>.lock`` (see the module docstring)."""

    def __init__(self, log: Path) -> None:
        self.path = log.with_name(log.name + ".lock")
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise InputError(f"cannot create the lock file {self.path} of trial log {log}: "
                             f"{err.strerror}", field="log") from None
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.read(fd, 200).decode("utf-8", "replace").strip() or "unknown"
                os.close(fd)
                raise LogInUseError(
                    f"trial log {log} is in use by another client ({holder}); a log takes one "
                    "writer at a time: wait for it to finish or use another --log",
                    field="log") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}".encode())
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None


@dataclass(frozen=True)
class TrialRow:
    """One trial as stored (see the module docstring for the fields and units)."""

    id: int
    started_at: float
    ended_at: float | None
    config: dict[str, Any]
    target: float
    model_name: str | None
    model_version: str | None
    status: str
    fill_factor: float | None
    faults: list[str]


@dataclass(frozen=True)
class StepRow:
    """One step as stored; ``depth_map`` is (rows, cols) float32 or None."""

    trial_id: int
    index: int
    kind: str
    started_at: float
    duration_s: float | None
    depth_map: np.ndarray | None
    action: list[float] | None
    decision: dict[str, Any] | None
    data: dict[str, Any] | None


@dataclass(frozen=True)
class ExportResult:
    """What :meth:`TrialStore.export` did: the data-set directory, trials written now, trials
    already there, the trials skipped ``(trial id, reason)`` because they are incomplete or of
    another rig, and the trials skipped because their rows are damaged or their values
    implausible ``(trial id, what)``."""

    path: Path
    written: int
    present: int
    skipped: list[tuple[int, str]]
    damaged: list[tuple[int, str]] = field(default_factory=list)


@dataclass(frozen=True)
class Exportable:
    """The exportable trials of a log (:meth:`TrialStore.exportable`): their data-set manifest,
    their records (``trial_id`` the log id), and the trials skipped and damaged as in
    :class:`ExportResult`."""

    manifest: dict[str, Any]
    records: list[TrialRecord]
    skipped: list[tuple[int, str]]
    damaged: list[tuple[int, str]]


def _json(value: Any, field: str) -> str:
    try:
        return json.dumps(value, allow_nan=False, default=_json_default)
    except (TypeError, ValueError) as err:
        raise InputError(f"{field} is not JSON-serialisable: {err}", field=field) from None


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _finite(value: Any, field: str, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise InputError(f"{field} must be a number, got {value!r}", field=field)
    v = float(value)
    if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f" in [{lo}, {hi}]" if lo is not None or hi is not None else ""
        raise InputError(f"{field} must be finite{rng}, got {value!r}", field=field)
    return v


class TrialStore:
    """The trial log at ``path``. Use as a context manager or call close().

    A writer (the default) creates the log if missing, upgrades a schema-1 log and holds the
    log's writer lock until closed (:class:`LogInUseError` when another client holds it). With
    ``readonly=True`` the log must exist; it is opened read-only, takes no lock and refuses
    every write. Raises :class:`InputError` if ``path`` is not a trial log of a known schema
    version, :class:`DamagedLogError` if SQLite cannot read it.
    """

    def __init__(self, path: str | Path, *, readonly: bool = False) -> None:
        self.path = Path(path)
        self.readonly = bool(readonly)
        self._db: sqlite3.Connection | None = None
        self._lock: _WriterLock | None = None
        if self.path.is_dir():
            raise InputError(f"trial log path {self.path} is a directory", field="log")
        if not self.path.parent.exists():
            raise InputError(f"directory of trial log {self.path} does not exist", field="log")
        if self.readonly and not self.path.is_file():
            raise InputError(f"trial log {self.path} does not exist", field="log")
        if not self.readonly:
            self._lock = _WriterLock(self.path)
        try:
            try:
                if self.readonly:
                    uri = self.path.resolve().as_uri() + "?mode=ro"
                    self._db = sqlite3.connect(uri, uri=True, isolation_level=None,
                                               timeout=10.0)
                else:
                    # isolation_level=None: we open every transaction ourselves (BEGIN IMMEDIATE)
                    self._db = sqlite3.connect(str(self.path), isolation_level=None,
                                               timeout=10.0)
            except sqlite3.Error as err:
                raise InputError(f"cannot open trial log {self.path}: {err}",
                                 field="log") from None
            try:
                self._setup()
            except sqlite3.DatabaseError as err:
                if "malformed" in str(err) or "corrupt" in str(err):
                    raise DamagedLogError(f"trial log {self.path} is damaged: {err}",
                                          field="log") from None
                raise InputError(f"{self.path} is not a trial log: {err}", field="log") from None
        except BaseException:
            self.close()
            raise

    def _setup(self) -> None:
        db = self._conn
        version = db.execute("PRAGMA user_version").fetchone()[0]
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if version == 0 and not tables and not self.readonly:
            mode = db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise InputError(f"trial log {self.path} cannot use WAL mode (got {mode})",
                                 field="log")
            # DDL and user_version are transactional in SQLite: creation is all or nothing.
            db.execute("BEGIN IMMEDIATE")
            try:
                for statement in _SCHEMA.split(";"):
                    if statement.strip():
                        db.execute(statement)
                db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")
        elif version not in (1, SCHEMA_VERSION) or not {"trials", "steps"} <= tables:
            raise InputError(
                f"{self.path} is not a trial log of schema version {SCHEMA_VERSION} "
                f"(found version {version}, tables {sorted(tables)})",
                field="log",
            )
        elif version == 1 and self.readonly:
            raise InputError(f"trial log {self.path} is of schema version 1 (no row digests): "
                             "open it once with a writer (bucketfill-edge run or collect) to "
                             "upgrade it", field="log")
        elif not self.readonly:
            db.execute("PRAGMA journal_mode=WAL")
            if version == 1:
                self._upgrade_from_1()
        if not self.readonly:
            db.execute("PRAGMA synchronous=FULL")
        db.execute("PRAGMA foreign_keys=ON")

    def _upgrade_from_1(self) -> None:
        """Schema 1 -> 2: add the digest column and digest every row as it is (one
        transaction)."""
        db = self._conn
        db.execute("BEGIN IMMEDIATE")
        try:
            for table, cols in (("trials", _TRIAL_COLS), ("steps", _STEP_COLS)):
                db.execute(f"ALTER TABLE {table} ADD COLUMN crc TEXT")
                names = ", ".join(c for c, _ in cols)
                key = "id" if table == "trials" else "trial_id, idx"
                for row in db.execute(f"SELECT {names} FROM {table}").fetchall():
                    where = " AND ".join(f"{k.strip()}=?" for k in key.split(","))
                    params = (row[0],) if table == "trials" else (row[0], row[1])
                    db.execute(f"UPDATE {table} SET crc=? WHERE {where}",
                               (_row_digest(table, cols, row), *params))
            db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def _conn(self) -> sqlite3.Connection:
        if self._db is None:
            raise InputError("the trial log is closed", field="log")
        return self._db

    def close(self) -> None:
        """Close the log (checkpoints the WAL) and release the writer lock. Safe to call
        twice."""
        try:
            if self._db is not None:
                self._db.close()
                self._db = None
        finally:
            if self._lock is not None:
                self._lock.release()
                self._lock = None

    def __enter__(self) -> TrialStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _damaged(self, err: sqlite3.DatabaseError, where: str) -> DamagedLogError:
        return DamagedLogError(f"trial log {self.path} is damaged ({where}): {err}", field="log")

    def _write(self, work: Any) -> Any:
        """Run ``work(db)`` in one write transaction; SQLite's damage reports become
        :class:`DamagedLogError`."""
        if self.readonly:
            raise InputError(f"trial log {self.path} is open read-only", field="log")
        db = self._conn
        try:
            db.execute("BEGIN IMMEDIATE")
            try:
                out = work(db)
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")
        except sqlite3.DatabaseError as err:
            if isinstance(err, sqlite3.IntegrityError):
                raise
            raise self._damaged(err, "writing") from None
        return out

    # -- rows and digests -----------------------------------------------------------------

    def _trial_values(self, db: sqlite3.Connection, trial_id: int) -> tuple[Any, ...]:
        """The verified stored values of trial ``trial_id`` (``_TRIAL_COLS`` order)."""
        try:
            row = db.execute(f"SELECT {_TRIAL_SELECT}, crc FROM trials WHERE id=?",
                             (trial_id,)).fetchone()
        except sqlite3.DatabaseError as err:
            raise self._damaged(err, f"trial {trial_id}") from None
        if row is None:
            raise InputError(f"no trial with id {trial_id!r}", field="trial_id")
        self._verify("trials", _TRIAL_COLS, row, f"trial {trial_id}")
        return tuple(row[:-1])

    def _verify(self, table: str, cols: Sequence[tuple[str, str]], row: Sequence[Any],
                what: str) -> None:
        try:
            ok = row[-1] == _row_digest(table, cols, row[:-1])
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise DamagedLogError(f"{what} of trial log {self.path} is damaged: the stored row "
                                  "does not match its digest", field="log")

    # -- writing --------------------------------------------------------------------------

    def begin_trial(
        self,
        *,
        config: dict[str, Any],
        target: float,
        model_name: str | None = None,
        model_version: str | None = None,
        started_at: float | None = None,
    ) -> int:
        """Start a trial (status ``running``) and return its id. ``target`` is a fill fraction."""
        if not isinstance(config, dict):
            raise InputError("config must be a JSON object (dict)", field="config")
        tgt = _finite(target, "target", 0.0, 2.0)
        for name, val in (("model_name", model_name), ("model_version", model_version)):
            if val is not None and not isinstance(val, str):
                raise InputError(f"{name} must be a string or None", field=name)
        t0 = time.time() if started_at is None else _finite(started_at, "started_at")
        cfg = _json(config, "config")

        def work(db: sqlite3.Connection) -> int:
            cur = db.execute(
                "INSERT INTO trials (started_at, config, target, model_name, model_version,"
                " status, crc) VALUES (?, ?, ?, ?, ?, 'running', '')",
                (t0, cfg, tgt, model_name, model_version))
            tid = int(cur.lastrowid or 0)
            values = (tid, t0, None, cfg, tgt, model_name, model_version, "running", None, "[]")
            db.execute("UPDATE trials SET crc=? WHERE id=?",
                       (_row_digest("trials", _TRIAL_COLS, values), tid))
            return tid

        return int(self._write(work))

    def _running(self, db: sqlite3.Connection, trial_id: int) -> tuple[Any, ...]:
        values = self._trial_values(db, trial_id)
        if values[7] != "running":
            raise InputError(f"trial {trial_id} has ended ({values[7]}); it takes no more writes",
                             field="trial_id")
        return values

    def _update_trial(self, db: sqlite3.Connection, values: Sequence[Any]) -> None:
        db.execute("UPDATE trials SET ended_at=?, status=?, fill_factor=?, faults=?, crc=?"
                   " WHERE id=?",
                   (values[2], values[7], values[8], values[9],
                    _row_digest("trials", _TRIAL_COLS, values), values[0]))

    def add_step(
        self,
        trial_id: int,
        kind: str,
        *,
        depth_map: np.ndarray | None = None,
        action: Sequence[float] | np.ndarray | None = None,
        decision: dict[str, Any] | None = None,
        data: dict[str, Any] | None = None,
        started_at: float | None = None,
        duration_s: float | None = None,
    ) -> int:
        """Append one step to a running trial in its own transaction; return its index (0, 1, …).

        ``depth_map`` (H, W) metres (stored float32), ``action`` a flat list of floats (the scoop
        action u (3,) or the drag length (1,)), ``decision`` / ``data`` JSON objects,
        ``duration_s`` seconds.
        """
        if kind not in STEP_KINDS:
            raise InputError(f"step kind must be one of {STEP_KINDS}, got {kind!r}", field="kind")
        blob, rows, cols = None, None, None
        if depth_map is not None:
            dm = np.asarray(depth_map)
            if dm.ndim != 2 or dm.size == 0 or not np.issubdtype(dm.dtype, np.number):
                raise InputError(f"depth_map must be a non-empty 2-D numeric array, got shape "
                                 f"{dm.shape}", field="depth_map")
            if not np.all(np.isfinite(dm)):
                raise InputError("depth_map must be finite (inpaint before logging)",
                                 field="depth_map")
            blob = np.ascontiguousarray(dm, dtype="<f4").tobytes()
            rows, cols = int(dm.shape[0]), int(dm.shape[1])
        act = None
        if action is not None:
            a = np.asarray(action, dtype=float).ravel()
            if not np.all(np.isfinite(a)):
                raise InputError("action must be finite", field="action")
            act = _json(a.tolist(), "action")
        for name, obj in (("decision", decision), ("data", data)):
            if obj is not None and not isinstance(obj, dict):
                raise InputError(f"{name} must be a JSON object (dict)", field=name)
        dur = None if duration_s is None else _finite(duration_s, "duration_s", 0.0)
        t0 = time.time() if started_at is None else _finite(started_at, "started_at")
        dec = None if decision is None else _json(decision, "decision")
        dat = None if data is None else _json(data, "data")

        def work(db: sqlite3.Connection) -> int:
            self._running(db, trial_id)
            idx = int(db.execute("SELECT COALESCE(MAX(idx) + 1, 0) FROM steps WHERE trial_id=?",
                                 (trial_id,)).fetchone()[0])
            values = (trial_id, idx, kind, t0, dur, blob, rows, cols, act, dec, dat)
            db.execute(
                f"INSERT INTO steps ({_STEP_SELECT}, crc) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?,"
                " ?)", (*values, _row_digest("steps", _STEP_COLS, values)))
            return idx

        return int(self._write(work))

    def add_fault(self, trial_id: int, fault: str) -> None:
        """Record a fault (one line of text) on a running trial, committed at once."""
        if not isinstance(fault, str) or not fault:
            raise InputError("fault must be a non-empty string", field="fault")

        def work(db: sqlite3.Connection) -> None:
            values = list(self._running(db, trial_id))
            values[9] = _json([*json.loads(values[9]), fault], "faults")
            self._update_trial(db, values)

        self._write(work)

    def end_trial(
        self,
        trial_id: int,
        status: str,
        *,
        fill_factor: float | None = None,
        faults: Sequence[str] = (),
        ended_at: float | None = None,
    ) -> None:
        """Close a running trial with ``status`` in ``ok | aborted | degraded``, the outcome
        ``fill_factor`` (fraction) and any further ``faults``."""
        if status not in FINAL_STATUSES:
            raise InputError(f"status must be one of {FINAL_STATUSES}, got {status!r}",
                             field="status")
        ff = None if fill_factor is None else _finite(fill_factor, "fill_factor", 0.0, 10.0)
        if isinstance(faults, str) or not all(isinstance(f, str) and f for f in faults):
            raise InputError("faults must be a sequence of non-empty strings", field="faults")
        t1 = time.time() if ended_at is None else _finite(ended_at, "ended_at")

        def work(db: sqlite3.Connection) -> None:
            values = list(self._running(db, trial_id))
            values[2], values[7], values[8] = t1, status, ff
            values[9] = _json([*json.loads(values[9]), *faults], "faults")
            self._update_trial(db, values)

        self._write(work)

    def close_interrupted(
        self, fault: str = "interrupted: the client stopped mid-trial"
    ) -> list[int]:
        """Mark every trial still ``running`` (left by a crash) as ``aborted`` with ``fault``;
        return their ids. The writer lock guarantees no other client is writing. A running trial
        whose row is damaged is left as it is (the export reports it)."""
        try:
            ids = [r[0] for r in self._conn.execute(
                "SELECT id FROM trials WHERE status='running'")]
        except sqlite3.DatabaseError as err:
            raise self._damaged(err, "reading the trials") from None
        closed = []
        for tid in ids:
            try:
                self.end_trial(tid, "aborted", faults=[fault])
            except DamagedLogError:
                continue
            closed.append(tid)
        return closed

    # -- reading --------------------------------------------------------------------------

    def trial(self, trial_id: int) -> TrialRow:
        """The trial ``trial_id``; raises :class:`InputError` if there is none and
        :class:`DamagedLogError` if its row is damaged."""
        r = self._trial_values(self._conn, trial_id)
        try:
            config, faults = json.loads(r[3]), json.loads(r[9])
        except ValueError:
            raise DamagedLogError(f"trial {trial_id} of trial log {self.path} is damaged: its "
                                  "JSON does not parse", field="log") from None
        return TrialRow(r[0], r[1], r[2], config, r[4], r[5], r[6], r[7], r[8], faults)

    def trial_ids(self) -> list[int]:
        """The ids of every trial, in order (raises :class:`DamagedLogError` when SQLite cannot
        read the trials table)."""
        try:
            return [int(r[0]) for r in self._conn.execute("SELECT id FROM trials ORDER BY id")]
        except sqlite3.DatabaseError as err:
            raise self._damaged(err, "reading the trials") from None

    def trials(self, status: str | None = None) -> list[TrialRow]:
        """All trials (optionally only those with ``status``), by id; raises
        :class:`DamagedLogError` at the first damaged one."""
        if status is not None and status not in TRIAL_STATUSES:
            raise InputError(f"status must be one of {TRIAL_STATUSES}", field="status")
        rows = [self.trial(i) for i in self.trial_ids()]
        return [t for t in rows if status is None or t.status == status]

    def steps(self, trial_id: int) -> list[StepRow]:
        """The steps of trial ``trial_id`` in order."""
        self.trial(trial_id)
        return list(self.iter_steps(trial_id))

    def iter_steps(self, trial_id: int) -> Iterator[StepRow]:
        """Iterate the steps of trial ``trial_id`` in order (each verified against its
        digest; :class:`DamagedLogError` names the first damaged one)."""
        try:
            rows = self._conn.execute(
                f"SELECT {_STEP_SELECT}, crc FROM steps WHERE trial_id=? ORDER BY idx",
                (trial_id,)).fetchall()
        except sqlite3.DatabaseError as err:
            raise self._damaged(err, f"steps of trial {trial_id}") from None
        for r in rows:
            what = f"step {r[1]} of trial {trial_id}"
            self._verify("steps", _STEP_COLS, r, what)
            try:
                dm = None
                if r[5] is not None:
                    dm = np.frombuffer(r[5], dtype="<f4").reshape(r[6], r[7]).copy()
                yield StepRow(
                    trial_id=r[0], index=r[1], kind=r[2], started_at=r[3], duration_s=r[4],
                    depth_map=dm,
                    action=None if r[8] is None else json.loads(r[8]),
                    decision=None if r[9] is None else json.loads(r[9]),
                    data=None if r[10] is None else json.loads(r[10]),
                )
            except (ValueError, TypeError):
                raise DamagedLogError(f"{what} of trial log {self.path} is damaged: its values "
                                      "do not decode", field="log") from None

    def check(self) -> list[tuple[int, str]]:
        """Verify every trial and step against its digest: ``(trial id, what)`` of each damaged
        trial (empty when the log is sound). Raises :class:`DamagedLogError` when SQLite cannot
        read the trials table at all."""
        damaged = []
        for tid in self.trial_ids():
            try:
                self.steps(tid)
            except DamagedLogError as err:
                damaged.append((tid, err.message))
        return damaged

    # -- export ---------------------------------------------------------------------------

    def export(self, out_dir: str | Path, statuses: Sequence[str] = ("ok", "degraded"),
               trial_ids: Sequence[int] | None = None) -> ExportResult:
        """Write the finished trials with a status in ``statuses`` into the trial data set
        ``out_dir`` (:mod:`bucketfill.core.trials`; created, or appended to: trials already
        there are kept, so a re-export adds only the new ones).

        A trial is exported when its config holds the data-set manifest (``config["dataset"]``,
        written by the dig loop), it has a penetration, one depth map after it and after each
        drag step, one scoop and a final weighing (``data["phase"] == "final"``). Its data-set
        ``trial_id`` is its log id. Trials whose manifest differs from the first exported one
        (another rig) or that lack those steps are skipped with the reason; trials whose rows
        are damaged or whose values are implausible for their rig are skipped into
        ``damaged``. ``trial_ids`` restricts the export to those trials (a collector exporting
        as it goes). Raises :class:`InputError` for a bad status, when nothing can be exported,
        or when ``out_dir`` holds a data set of another manifest or is not a directory (nothing
        is then written).
        """
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise InputError(f"export target {out} exists and is not a directory", field="out")
        found = self.exportable(statuses, trial_ids)
        writer = TrialWriter(out, found.manifest)
        done = writer.completed_ids()
        written = 0
        for rec in found.records:
            if rec.trial_id in done:
                continue
            writer.append(rec)
            written += 1
        return ExportResult(path=out, written=written, present=len(found.records) - written,
                            skipped=found.skipped, damaged=found.damaged)

    def exportable(self, statuses: Sequence[str] = ("ok", "degraded"),
                   trial_ids: Sequence[int] | None = None) -> Exportable:
        """The trials :meth:`export` would write, as data-set records with their manifest, and
        the trials it would skip (the same rules and errors; nothing is written). The central
        trial store's upload (``bucketfill-edge export --out postgresql://...``) reads them."""
        if isinstance(statuses, str) or not statuses or \
                any(st not in FINAL_STATUSES for st in statuses):
            raise InputError(f"statuses must be a non-empty subset of {FINAL_STATUSES}",
                             field="status")
        records: list[TrialRecord] = []
        skipped: list[tuple[int, str]] = []
        damaged: list[tuple[int, str]] = []
        manifest: dict[str, Any] | None = None
        ids = self.trial_ids() if trial_ids is None else sorted({int(i) for i in trial_ids})
        for tid in ids:
            try:
                trial = self.trial(tid)
                if trial.status not in statuses:
                    continue
                candidate = trial.config.get("dataset")
                if not isinstance(candidate, dict):
                    skipped.append((trial.id, "its config holds no data-set manifest"))
                    continue
                if manifest is not None and candidate != manifest:
                    skipped.append((trial.id, "recorded on another rig (its manifest differs)"))
                    continue
                record = self._record(trial)
                faults = implausible_values(record, candidate)
                if faults:
                    damaged.append((trial.id, "implausible values: " + "; ".join(faults)))
                    continue
            except DamagedLogError as err:
                damaged.append((tid, err.message))
                continue
            except InputError as err:
                skipped.append((tid, err.message))
                continue
            manifest = candidate if manifest is None else manifest
            records.append(record)
        if manifest is None or not records:
            why = "; ".join(f"trial {i}: {r}" for i, r in (damaged + skipped)[:3])
            raise InputError(f"no exportable trial with status in {list(statuses)} in "
                             f"{self.path}" + (f" ({why})" if why else ""), field="log")
        return Exportable(manifest=manifest, records=records, skipped=skipped, damaged=damaged)

    def _record(self, trial: TrialRow) -> TrialRecord:
        """The data-set record of a finished trial; InputError naming what is missing."""
        maps: list[np.ndarray] = []
        drags: list[float] = []
        depth: float | None = None
        u: list[float] | None = None
        fill: float | None = None
        for st in self.iter_steps(trial.id):
            if st.kind == "penetrate" and st.action:
                depth = float(st.action[0])
            elif st.kind == "observe" and st.depth_map is not None:
                maps.append(st.depth_map.astype(np.float64))
            elif st.kind == "drag" and st.action:
                drags.append(float(st.action[0]))
            elif st.kind == "scoop" and st.action:
                if u is not None:
                    raise InputError("more than one scoop", field="steps")
                u = [float(v) for v in st.action]
            elif st.kind == "weigh" and (st.data or {}).get("phase") == "final":
                fill = float(st.data["fill_factor"]) if st.data else None
        if depth is None or u is None or fill is None:
            missing = [n for n, v in (("penetration", depth), ("scoop", u),
                                      ("final weighing", fill)) if v is None]
            raise InputError(f"no {', no '.join(missing)} step", field="steps")
        if len(maps) != len(drags) + 1:
            raise InputError(f"{len(maps)} depth maps for {len(drags)} drag steps (need one "
                             "after penetrating and one after each drag)", field="steps")
        if len({m.shape for m in maps}) != 1:
            raise InputError("its depth maps differ in shape", field="steps")
        plan = trial.config.get("plan") if isinstance(trial.config.get("plan"), dict) else {}
        seed = plan.get("seed", 0) if isinstance(plan, dict) else 0
        return TrialRecord(
            trial_id=trial.id, seed=int(seed) if isinstance(seed, int) and seed >= 0 else 0,
            drag_depth=depth, drag_lengths=np.asarray(drags, dtype=float),
            maps=np.stack(maps), u=np.asarray(u, dtype=float), fill_factor=fill,
            meta={"source": "edge-log", "log": str(self.path), "status": trial.status,
                  "target": trial.target, "model_name": trial.model_name,
                  "model_version": trial.model_version, "faults": trial.faults,
                  "controller": trial.config.get("controller")})

    def check_pages(self) -> None:
        """SQLite's ``PRAGMA quick_check`` of every page (reads the whole file once); raises
        :class:`DamagedLogError` with SQLite's first complaint. A writer calls it before the arm
        moves, so a damaged log stops the run before a trial starts, not in its middle."""
        try:
            rows = [r[0] for r in self._conn.execute("PRAGMA quick_check")]
        except sqlite3.DatabaseError as err:
            raise self._damaged(err, "checking its pages") from None
        if rows != ["ok"]:
            raise DamagedLogError(f"trial log {self.path} is damaged: {rows[0]}", field="log")

    def integrity_ok(self) -> bool:
        """Whether SQLite's ``PRAGMA integrity_check`` passes."""
        try:
            return bool(self._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok")
        except sqlite3.DatabaseError:
            return False
