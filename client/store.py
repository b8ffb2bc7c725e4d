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

Export (:meth:`TrialStore.export`, ``bucketfill-edge export``) turns the finished trials into the
training data set of :mod:`bucketfill.core.trials`, so trials from the rig retrain the models.
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.trials import TrialRecord, TrialWriter

SCHEMA_VERSION = 1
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
    faults        TEXT NOT NULL DEFAULT '[]'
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
    PRIMARY KEY (trial_id, idx)
);
"""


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
    already there, and the trials skipped ``(trial id, reason)``."""

    path: Path
    written: int
    present: int
    skipped: list[tuple[int, str]]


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
    """The trial log at ``path`` (created if missing). Use as a context manager or call close().

    Raises :class:`InputError` if ``path`` is not a trial log of this schema version.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise InputError(f"trial log path {self.path} is a directory", field="log")
        if not self.path.parent.exists():
            raise InputError(f"directory of trial log {self.path} does not exist", field="log")
        try:
            # isolation_level=None: we open every transaction ourselves (BEGIN IMMEDIATE).
            self._db = sqlite3.connect(str(self.path), isolation_level=None, timeout=10.0)
        except sqlite3.Error as err:
            raise InputError(f"cannot open trial log {self.path}: {err}", field="log") from None
        try:
            self._setup()
        except sqlite3.DatabaseError as err:
            self._db.close()
            raise InputError(f"{self.path} is not a trial log: {err}", field="log") from None
        except InputError:
            self._db.close()
            raise

    def _setup(self) -> None:
        db = self._db
        version = db.execute("PRAGMA user_version").fetchone()[0]
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if version == 0 and not tables:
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
        elif version != SCHEMA_VERSION or not {"trials", "steps"} <= tables:
            raise InputError(
                f"{self.path} is not a trial log of schema version {SCHEMA_VERSION} "
                f"(found version {version}, tables {sorted(tables)})",
                field="log",
            )
        else:
            db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
        db.execute("PRAGMA foreign_keys=ON")

    # -- lifecycle ------------------------------------------------------------------------

    def close(self) -> None:
        """Close the log (checkpoints the WAL). Safe to call twice."""
        if self._db is not None:
            self._db.close()
            self._db = None  # type: ignore[assignment]

    def __enter__(self) -> TrialStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _tx(self, sql: str, params: Sequence[Any]) -> sqlite3.Cursor:
        if self._db is None:
            raise InputError("the trial log is closed", field="log")
        self._db.execute("BEGIN IMMEDIATE")
        try:
            cur = self._db.execute(sql, params)
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        self._db.execute("COMMIT")
        return cur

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
        cur = self._tx(
            "INSERT INTO trials (started_at, config, target, model_name, model_version, status)"
            " VALUES (?, ?, ?, ?, ?, 'running')",
            (t0, _json(config, "config"), tgt, model_name, model_version),
        )
        return int(cur.lastrowid or 0)

    def _check_running(self, trial_id: int) -> None:
        row = self._db.execute("SELECT status FROM trials WHERE id=?", (trial_id,)).fetchone() \
            if self._db is not None else None
        if row is None:
            raise InputError(f"no trial with id {trial_id!r}", field="trial_id")
        if row[0] != "running":
            raise InputError(f"trial {trial_id} has ended ({row[0]}); it takes no more writes",
                             field="trial_id")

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
        self._check_running(trial_id)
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
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            idx = db.execute("SELECT COALESCE(MAX(idx) + 1, 0) FROM steps WHERE trial_id=?",
                             (trial_id,)).fetchone()[0]
            db.execute(
                "INSERT INTO steps (trial_id, idx, kind, started_at, duration_s, depth_map,"
                " depth_rows, depth_cols, action, decision, data)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (trial_id, idx, kind, t0, dur, blob, rows, cols, act, dec, dat),
            )
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")
        return int(idx)

    def add_fault(self, trial_id: int, fault: str) -> None:
        """Record a fault (one line of text) on a running trial, committed at once."""
        if not isinstance(fault, str) or not fault:
            raise InputError("fault must be a non-empty string", field="fault")
        self._check_running(trial_id)
        self._tx("UPDATE trials SET faults = json_insert(faults, '$[#]', ?) WHERE id=?",
                 (fault, trial_id))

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
        self._check_running(trial_id)
        t1 = time.time() if ended_at is None else _finite(ended_at, "ended_at")
        existing = json.loads(self._db.execute("SELECT faults FROM trials WHERE id=?",
                                               (trial_id,)).fetchone()[0])
        self._tx(
            "UPDATE trials SET status=?, fill_factor=?, ended_at=?, faults=? WHERE id=?",
            (status, ff, t1, _json([*existing, *faults], "faults"), trial_id),
        )

    def close_interrupted(
        self, fault: str = "interrupted: the client stopped mid-trial"
    ) -> list[int]:
        """Mark every trial still ``running`` (left by a crash) as ``aborted`` with ``fault``;
        return their ids. Call it at start-up when no other client writes to this log."""
        ids = [r[0] for r in self._db.execute("SELECT id FROM trials WHERE status='running'")]
        for tid in ids:
            self.end_trial(tid, "aborted", faults=[fault])
        return ids

    # -- reading --------------------------------------------------------------------------

    def trial(self, trial_id: int) -> TrialRow:
        """The trial ``trial_id``; raises :class:`InputError` if there is none."""
        row = self._db.execute(
            "SELECT id, started_at, ended_at, config, target, model_name, model_version, status,"
            " fill_factor, faults FROM trials WHERE id=?", (trial_id,)
        ).fetchone()
        if row is None:
            raise InputError(f"no trial with id {trial_id!r}", field="trial_id")
        return TrialRow(row[0], row[1], row[2], json.loads(row[3]), row[4], row[5], row[6],
                        row[7], row[8], json.loads(row[9]))

    def trials(self, status: str | None = None) -> list[TrialRow]:
        """All trials (optionally only those with ``status``), by id."""
        if status is not None and status not in TRIAL_STATUSES:
            raise InputError(f"status must be one of {TRIAL_STATUSES}", field="status")
        ids = [r[0] for r in self._db.execute(
            "SELECT id FROM trials WHERE (? IS NULL OR status=?) ORDER BY id", (status, status))]
        return [self.trial(i) for i in ids]

    def steps(self, trial_id: int) -> list[StepRow]:
        """The steps of trial ``trial_id`` in order."""
        self.trial(trial_id)
        return list(self.iter_steps(trial_id))

    def iter_steps(self, trial_id: int) -> Iterator[StepRow]:
        """Iterate the steps of trial ``trial_id`` in order."""
        for r in self._db.execute(
            "SELECT trial_id, idx, kind, started_at, duration_s, depth_map, depth_rows,"
            " depth_cols, action, decision, data FROM steps WHERE trial_id=? ORDER BY idx",
            (trial_id,),
        ):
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
        (another rig) or that lack those steps are skipped with the reason. ``trial_ids``
        restricts the export to those trials (a collector exporting as it goes). Raises
        :class:`InputError` for a bad status, when nothing can be exported, or when ``out_dir``
        holds a data set of another manifest (nothing is then written).
        """
        if isinstance(statuses, str) or not statuses or \
                any(st not in FINAL_STATUSES for st in statuses):
            raise InputError(f"statuses must be a non-empty subset of {FINAL_STATUSES}",
                             field="status")
        records: list[TrialRecord] = []
        skipped: list[tuple[int, str]] = []
        manifest: dict[str, Any] | None = None
        wanted = None if trial_ids is None else {int(i) for i in trial_ids}
        trials = self.trials() if wanted is None else [self.trial(i) for i in sorted(wanted)]
        for trial in trials:
            if trial.status not in statuses:
                continue
            candidate = trial.config.get("dataset")
            if not isinstance(candidate, dict):
                skipped.append((trial.id, "its config holds no data-set manifest"))
                continue
            if manifest is None:
                manifest = candidate
            elif candidate != manifest:
                skipped.append((trial.id, "recorded on another rig (its manifest differs)"))
                continue
            try:
                records.append(self._record(trial))
            except InputError as err:
                skipped.append((trial.id, err.message))
        if manifest is None or not records:
            why = "; ".join(f"trial {i}: {r}" for i, r in skipped[:3])
            raise InputError(f"no exportable trial with status in {list(statuses)} in "
                             f"{self.path}" + (f" ({why})" if why else ""), field="log")
        writer = TrialWriter(out_dir, manifest)
        done = writer.completed_ids()
        written = 0
        for rec in records:
            if rec.trial_id in done:
                continue
            writer.append(rec)
            written += 1
        return ExportResult(path=Path(out_dir), written=written,
                            present=len(records) - written, skipped=skipped)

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

    def integrity_ok(self) -> bool:
        """Whether SQLite's ``PRAGMA integrity_check`` passes."""
        return bool(self._db.execute("PRAGMA integrity_check").fetchone()[0] == "ok")
