"""The central trial store of a fleet: one PostgreSQL database that many rigs upload their
finished trials to and that ``bucketfill train --data postgresql://...`` reads.

The edge's SQLite log (``bucketfill.client.store``) stays the embedded default on each rig;
``bucketfill-edge export --log LOG --out postgresql://... --rig NAME`` uploads a log's finished
trials here in the form of the on-disk trial data set (:mod:`bucketfill.core.trials`), so that
reading the store back gives, trial for trial, what ``bucketfill-edge export --out DIR`` would
have written to a directory.

The driver is psycopg 3 (the ``fleet`` extra), imported only when a store is opened, so the
edge install without it runs everything else; without it a store URL is refused in one line
naming the extra.

**Where a store lives.** A URL ``postgresql://[user[:password]@]host[:port]/dbname[?param=...]``
in libpq's syntax (every libpq parameter works, e.g. ``sslmode=require`` or
``connect_timeout=5``; keep the password out of the URL with ``PGPASSWORD`` or a
``~/.pgpass`` file). The tables are created in the first schema of the connection's
``search_path``, so one database may hold several stores, one per schema
(``?options=-csearch_path%3Dfleet_b``).

**Schema and migrations.** The schema is versioned: :data:`MIGRATIONS` lists every migration
(version, name, SQL); ``bucketfill_schema`` records each one applied (version, name, SHA-256 of
its SQL, time). An uploader applies the missing ones in order, each in its own transaction
together with its row (PostgreSQL's DDL is transactional: a migration is applied fully or not
at all), under a transaction-scoped advisory lock, so concurrent first uploads migrate once. A
store recording a version this code does not know (newer software wrote it), or a migration
whose recorded SQL differs from this code's, is refused with :class:`StoreSchemaError`; a
reader (training) never migrates and refuses a store that is not at :data:`SCHEMA_VERSION`.

Tables (version 2):

- ``bucketfill_kind``: one row, the *rig kind* every trial of the store shares: the rig's
  part of the data-set manifest (:data:`KIND_KEYS`: ``scoop_box``, ``drag_step``,
  ``depth_map``, ``bucket``, and the rig facts :data:`KIND_WORLD_FACTS` of its ``world``:
  soil density, stroke, scoop angles, penetration depths) as canonical JSON and its SHA-256.
  The first upload sets it; an upload of another kind is refused
  (:class:`UploadConflictError`), so a store never mixes depth-map grids, action boxes or rigs
  that a bundle would describe differently.
- ``bucketfill_manifests``: each distinct full data-set manifest (canonical JSON, its SHA-256
  unique); rigs of one kind differ in their ``world`` notes (a UR controller's host, a
  simulator's seed).
- ``bucketfill_uploads``: one row per upload (rig, source log, client host, time, trials written
  and already present).
- ``bucketfill_trials``: one row per trial: the store's ``id`` (the data-set ``trial_id`` on
  reading), ``rig`` and ``rig_trial_id`` (the trial's id in the rig's log; unique together),
  ``checksum``, ``manifest_id``, ``upload_id``, ``seed``, ``drag_depth`` (m),
  ``drag_lengths`` (float8[], m), ``u`` (float8[3], m), ``fill_factor`` (fraction), ``maps``
  (float64 little-endian C-order bytes of (``n_maps``, ``map_rows``, ``map_cols``), m),
  ``meta`` (JSON text as the data set writes it), ``crc``.

**Idempotent upload.** A trial is keyed by (rig, rig trial id); ``checksum`` is the SHA-256 of
its measurements and manifest (not of ``meta``, which names the log's path on the rig). An
upload inserts each trial unless its key is present: present with the same checksum, it is
counted as already there (re-uploading a log adds nothing); present with another checksum, the
whole upload is refused with :class:`UploadConflictError` naming the trial (another log under
the same rig name, or an edited log) and nothing of it is stored. One upload is one
transaction: concurrent uploads (several rigs, or one log twice) serialise on the key's unique
index, so no trial is lost or stored twice.

**Damage.** ``crc`` is a BLAKE2b digest of the row's identity (rig, rig trial id, checksum,
manifest id, meta); on reading, the checksum is recomputed from the stored measurements and
both are compared, so a changed number, map byte or JSON text raises
:class:`DamagedStoreError` naming the trial. Reading never writes.
"""

from __future__ import annotations

import hashlib
import json
import re
import socket
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.trials import (
    FORMAT,
    VERSION,
    TrialRecord,
    implausible_values,
    scoop_data,
    stacked_maps,
)

URL_SCHEMES = ("postgresql://", "postgres://")
#: The manifest keys that every trial of one store shares (its rig kind) ...
KIND_KEYS = ("scoop_box", "drag_step", "depth_map", "bucket")
#: ... and the rig facts of its ``world`` (those :func:`bucketfill.core.rig.rig_of_dataset`
#: reads; ``theta_start`` is 0 where absent, any other fact a world lacks counts as null).
KIND_WORLD_FACTS = ("density", "stroke", "theta_start", "theta_end", "depth_min", "depth_max")
#: Seconds to wait for the server when the URL names no ``connect_timeout``.
CONNECT_TIMEOUT_S = 10
#: Trials fetched per query while reading.
READ_BATCH = 64
#: The key of the advisory lock that serialises migrations (per database).
_MIGRATION_LOCK = 0x6275636B6574  # "bucket"
_RIG_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:@/+-]{0,127}")


@dataclass(frozen=True)
class Migration:
    """One step of the store's schema: ``version`` (1, 2, ...), a ``name`` and its ``sql``."""

    version: int
    name: str
    sql: str

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.sql.encode()).hexdigest()


MIGRATIONS: tuple[Migration, ...] = (
    Migration(1, "trials", """
CREATE TABLE bucketfill_kind (
    one          boolean PRIMARY KEY DEFAULT true CHECK (one),
    kind_sha256  text NOT NULL,
    kind         text NOT NULL
);
CREATE TABLE bucketfill_manifests (
    id        bigserial PRIMARY KEY,
    sha256    text NOT NULL UNIQUE,
    manifest  text NOT NULL
);
CREATE TABLE bucketfill_trials (
    id            bigserial PRIMARY KEY,
    rig           text NOT NULL,
    rig_trial_id  bigint NOT NULL CHECK (rig_trial_id >= 0),
    checksum      text NOT NULL,
    manifest_id   bigint NOT NULL REFERENCES bucketfill_manifests(id),
    seed          numeric(20, 0) NOT NULL CHECK (seed >= 0),
    drag_depth    double precision NOT NULL,
    drag_lengths  double precision[] NOT NULL,
    u             double precision[] NOT NULL,
    fill_factor   double precision NOT NULL,
    n_maps        integer NOT NULL CHECK (n_maps >= 1),
    map_rows      integer NOT NULL CHECK (map_rows >= 1),
    map_cols      integer NOT NULL CHECK (map_cols >= 1),
    maps          bytea NOT NULL,
    meta          text NOT NULL,
    crc           text NOT NULL,
    uploaded_at   timestamptz NOT NULL DEFAULT now(),
    UNIQUE (rig, rig_trial_id)
);
"""),
    Migration(2, "uploads", """
CREATE TABLE bucketfill_uploads (
    id           bigserial PRIMARY KEY,
    rig          text NOT NULL,
    source       text,
    client_host  text,
    uploaded_at  timestamptz NOT NULL DEFAULT now(),
    written      integer,
    present      integer
);
ALTER TABLE bucketfill_trials ADD COLUMN upload_id bigint REFERENCES bucketfill_uploads(id);
"""),
)
#: The schema version this code writes and reads (the last migration's).
SCHEMA_VERSION = MIGRATIONS[-1].version

_SCHEMA_TABLE = """
CREATE TABLE IF NOT EXISTS bucketfill_schema (
    version     integer PRIMARY KEY,
    name        text NOT NULL,
    sha256      text NOT NULL,
    applied_at  timestamptz NOT NULL DEFAULT now()
)"""

_TRIAL_COLUMNS = ("id, rig, rig_trial_id, checksum, manifest_id, seed, drag_depth, drag_lengths, "
                  "u, fill_factor, n_maps, map_rows, map_cols, maps, meta, crc")


class StoreError(InputError):
    """The central trial store refused or failed a request (the message names what)."""


class StoreUnavailableError(StoreError):
    """The store's server cannot be reached, refuses the login, or dropped the connection."""


class StoreSchemaError(StoreError):
    """The database holds no trial store, or one of a schema version this code does not read."""


class DamagedStoreError(StoreError):
    """A stored trial does not match its checksum or digest, or does not decode."""


class UploadConflictError(StoreError):
    """An upload would contradict what the store holds (another rig kind, or a trial key that is
    present with other content); nothing of the upload is stored."""


@dataclass(frozen=True)
class UploadResult:
    """What :meth:`CentralStore.upload` did: the store (its URL without password), the rig, the
    trials written now (their store ids) and the number already there."""

    store: str
    rig: str
    written: int
    present: int
    ids: list[int]


# -- URLs ---------------------------------------------------------------------------------------


def is_store_url(text: object) -> bool:
    """Whether ``text`` names a central store (a ``postgresql://`` or ``postgres://`` URL)."""
    return isinstance(text, str) and text.lower().startswith(URL_SCHEMES)


def redact(url: str) -> str:
    """``url`` with its password (if any) replaced by ``***``: safe to print and to record."""
    url = re.sub(r"(://[^/@:]*):[^/@]*@", r"\1:***@", url)
    return re.sub(r"([?&]password=)[^&]*", r"\1***", url, flags=re.IGNORECASE)


def _driver() -> Any:
    try:
        import psycopg
    except ImportError:
        raise StoreError("a PostgreSQL trial store needs the driver psycopg: install the "
                         "fleet extra (pip install 'bucketfill[fleet]')", field="store") from None
    return psycopg


def check_url(url: object) -> dict[str, str]:
    """The libpq connection parameters of a store URL; :class:`StoreError` naming what is wrong
    (not a ``postgresql://`` URL, libpq cannot parse it, a port that is not a number)."""
    if not is_store_url(url):
        raise StoreError(f"a trial store URL starts with postgresql:// (got {redact(str(url))!r})",
                         field="store")
    text = str(url)
    psycopg = _driver()
    try:
        params: dict[str, str] = psycopg.conninfo.conninfo_to_dict(text)
    except psycopg.Error as err:
        raise StoreError(f"malformed trial store URL {redact(text)!r}: "
                         f"{_first_line(err)}", field="store") from None
    for part in str(params.get("port", "")).split(","):
        if part and not (part.isdigit() and 0 < int(part) < 65536):
            raise StoreError(f"malformed trial store URL {redact(text)!r}: port {part!r} is not a "
                             "number in 1-65535", field="store")
    return params


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return " ".join(text.splitlines()[0].split()) if text else type(err).__name__


def check_rig(rig: object) -> str:
    """A rig's name in a store: 1-128 characters, letters, digits and ``._:@/+-``, starting with
    a letter or digit (a host name, ``site/excavator-3``)."""
    if not isinstance(rig, str) or not _RIG_RE.fullmatch(rig):
        raise StoreError(f"rig name must be 1-128 characters of letters, digits and ._:@/+- "
                         f"starting with a letter or digit, got {rig!r}", field="rig")
    return rig


def default_rig() -> str:
    """This machine's host name as a rig name (characters outside the allowed set become -)."""
    name = re.sub(r"[^A-Za-z0-9._:@/+-]", "-", socket.gethostname())[:128]
    return name if name and name[0].isalnum() else f"rig-{name}".strip("-")[:128] or "rig"


# -- canonical forms and digests ---------------------------------------------------------------


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _manifest(manifest: Any) -> dict[str, Any]:
    """A data-set manifest normalised as :class:`bucketfill.core.trials.TrialWriter` writes it."""
    if not isinstance(manifest, dict):
        raise InputError("the data-set manifest must be a JSON object", field="manifest")
    missing = [k for k in (*KIND_KEYS, "world") if k not in manifest]
    if missing:
        raise InputError(f"the data-set manifest lacks {', '.join(map(repr, missing))}",
                         field="manifest")
    try:
        out: dict[str, Any] = json.loads(_canonical({**manifest, "format": FORMAT,
                                                     "version": VERSION}))
    except (TypeError, ValueError) as err:
        raise InputError(f"the data-set manifest is not JSON: {err}", field="manifest") from None
    return out


def _kind_of(manifest: dict[str, Any]) -> dict[str, Any]:
    raw = manifest.get("world")
    world: dict[str, Any] = raw if isinstance(raw, dict) else {}
    facts = {k: world.get(k, 0.0 if k == "theta_start" else None) for k in KIND_WORLD_FACTS}
    return {**{k: manifest[k] for k in KIND_KEYS}, "world": facts}


def _kind(manifest: dict[str, Any]) -> str:
    return _canonical(_kind_of(manifest))


def _f8(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype="<f8").tobytes()


def trial_checksum(manifest_sha: str, rig_trial_id: int, seed: int, drag_depth: float,
                   drag_lengths: np.ndarray, u: np.ndarray, fill_factor: float,
                   maps: np.ndarray) -> str:
    """The SHA-256 (hex) identifying one trial's content: its manifest's SHA-256, its id in the
    rig's log, seed, penetration depth, drag lengths, scoop action, fill factor and depth maps
    (shape and float64 bytes). ``meta`` is not part of it."""
    h = hashlib.sha256(b"bucketfill-trial\0")
    h.update(manifest_sha.encode() + b"\0")
    h.update(struct.pack("<qQ", int(rig_trial_id), int(seed)))
    h.update(struct.pack("<dd", float(drag_depth), float(fill_factor)))
    for arr in (np.asarray(drag_lengths, dtype=float), np.asarray(u, dtype=float)):
        h.update(struct.pack("<Q", arr.size) + _f8(arr))
    maps = np.asarray(maps, dtype=float)
    h.update(struct.pack("<3Q", *maps.shape) + _f8(maps))
    return h.hexdigest()


def _row_crc(rig: str, rig_trial_id: int, checksum: str, manifest_id: int, meta: str) -> str:
    h = hashlib.blake2b(b"bucketfill_trials", digest_size=16)
    for part in (rig, str(int(rig_trial_id)), checksum, str(int(manifest_id)), meta):
        raw = part.encode("utf-8", "surrogatepass")
        h.update(struct.pack("<Q", len(raw)) + raw)
    return h.hexdigest()


def fleet_manifest(manifests: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The manifest of trials recorded under ``manifests`` (all of one rig kind): the manifest
    itself when there is one; else every key on which they agree, ``seed`` None where the seeds
    differ, ``world`` the items on which every world agrees, and ``fleet``: the number of
    distinct manifests and the worlds and seeds of each (in store order)."""
    if not manifests:
        raise InputError("no manifests to combine", field="manifest")
    first = manifests[0]
    if all(m == first for m in manifests[1:]):
        return json.loads(json.dumps(first))
    out: dict[str, Any] = {}
    for key in first:
        values = [m.get(key) for m in manifests]
        if all(v == values[0] for v in values):
            out[key] = values[0]
        elif key == "world":
            worlds = [v if isinstance(v, dict) else {} for v in values]
            out["world"] = {k: v for k, v in worlds[0].items()
                            if all(k in w and w[k] == v for w in worlds[1:])}
        elif key == "seed":
            out["seed"] = None
    out["fleet"] = {"manifests": len(manifests),
                    "rigs": [{"seed": m.get("seed"), "world": m.get("world")} for m in manifests]}
    return json.loads(json.dumps(out))


# -- the store ----------------------------------------------------------------------------------


class CentralStore:
    """A connection to the central trial store at ``url``; a context manager (or call close()).

    With ``migrate=True`` (an uploader) the missing migrations are applied on opening; without
    (a reader) the store must exist at :data:`SCHEMA_VERSION`. Raises :class:`StoreError` for a
    malformed URL, :class:`StoreUnavailableError` when the server cannot be reached or refuses
    the login, :class:`StoreSchemaError` for a database without a store or of another version.
    """

    def __init__(self, url: str, *, migrate: bool = False) -> None:
        params = check_url(url)
        self.url = redact(url)
        self._psycopg = _driver()
        extra: dict[str, Any] = {"autocommit": True}
        if "connect_timeout" not in params:
            extra["connect_timeout"] = CONNECT_TIMEOUT_S
        if "application_name" not in params:
            extra["application_name"] = "bucketfill"
        try:
            self._conn: Any = self._psycopg.connect(url, **extra)
        except self._psycopg.Error as err:
            raise StoreUnavailableError(f"cannot connect to the trial store {self.url}: "
                                        f"{_first_line(err)}", field="store") from None
        try:
            if migrate:
                self.migrate()
            else:
                self._check_readable()
        except BaseException:
            self.close()
            raise

    # -- lifecycle

    def close(self) -> None:
        """Close the connection (safe to call twice)."""
        conn, self._conn = getattr(self, "_conn", None), None
        if conn is not None:
            conn.close()

    def __enter__(self) -> CentralStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def conn(self) -> Any:
        if self._conn is None:
            raise StoreError(f"the trial store {self.url} is closed", field="store")
        return self._conn

    def _failed(self, err: BaseException, doing: str) -> StoreError:
        """A driver error as one of ours (the transaction in flight has rolled back)."""
        psycopg = self._psycopg
        if isinstance(err, psycopg.OperationalError | psycopg.InterfaceError):
            return StoreUnavailableError(f"the trial store {self.url} failed while {doing}: "
                                         f"{_first_line(err)}; nothing of it was stored",
                                         field="store")
        if isinstance(err, psycopg.errors.UndefinedTable | psycopg.errors.UndefinedColumn):
            return StoreSchemaError(f"the trial store {self.url} does not have the tables of "
                                    f"schema version {SCHEMA_VERSION} ({doing}): "
                                    f"{_first_line(err)}", field="store")
        return StoreError(f"the trial store {self.url} refused {doing}: {_first_line(err)}",
                          field="store")

    # -- schema

    def applied(self) -> dict[int, str]:
        """The migrations the store records as applied: version → SHA-256 of its SQL (empty
        when the database holds no store)."""
        try:
            with self.conn.transaction(), self.conn.cursor() as cur:
                cur.execute("SELECT to_regclass('bucketfill_schema') IS NOT NULL")
                if not cur.fetchone()[0]:
                    return {}
                cur.execute("SELECT version, sha256 FROM bucketfill_schema ORDER BY version")
                return {int(v): str(s) for v, s in cur.fetchall()}
        except self._psycopg.Error as err:
            raise self._failed(err, "reading its schema version") from None

    def schema_version(self) -> int:
        """The highest migration applied (0: no store in this database)."""
        return max(self.applied(), default=0)

    def _check_known(self, applied: dict[int, str]) -> None:
        known = {m.version: m for m in MIGRATIONS}
        newer = sorted(v for v in applied if v not in known)
        if newer:
            raise StoreSchemaError(
                f"the trial store {self.url} is at schema version {max(applied)}, newer than this "
                f"bucketfill knows ({SCHEMA_VERSION}): upgrade bucketfill", field="store")
        for v, sha in applied.items():
            if sha != known[v].sha256:
                raise StoreSchemaError(
                    f"the trial store {self.url} records migration {v} ({known[v].name}) with "
                    "other SQL than this bucketfill's: it was made by another version; refusing "
                    "to touch it", field="store")
        gaps = [v for v in range(1, max(applied, default=0) + 1) if v not in applied]
        if gaps:
            raise StoreSchemaError(f"the trial store {self.url} lacks migration(s) "
                                   f"{gaps} below its version {max(applied)}", field="store")

    def _check_readable(self) -> None:
        applied = self.applied()
        if not applied:
            raise StoreSchemaError(
                f"{self.url} holds no bucketfill trial store (no bucketfill_schema table): "
                "upload a rig's log to it first (bucketfill-edge export --out URL)",
                field="store")
        self._check_known(applied)
        if max(applied) != SCHEMA_VERSION:
            raise StoreSchemaError(
                f"the trial store {self.url} is at schema version {max(applied)}, this "
                f"bucketfill reads version {SCHEMA_VERSION}: an upload with this bucketfill "
                "(bucketfill-edge export --out URL) migrates it", field="store")

    def migrate(self) -> list[int]:
        """Apply the missing migrations in order, each with its ``bucketfill_schema`` row in one
        transaction under the migration lock; return the versions applied now (empty when the
        store was current)."""
        done: list[int] = []
        for m in MIGRATIONS:
            try:
                with self.conn.transaction(), self.conn.cursor() as cur:
                    cur.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATION_LOCK,))
                    cur.execute(_SCHEMA_TABLE)
                    cur.execute("SELECT version, sha256 FROM bucketfill_schema")
                    applied = {int(v): str(s) for v, s in cur.fetchall()}
                    self._check_known(applied)
                    if m.version in applied:
                        continue
                    cur.execute(m.sql)
                    cur.execute("INSERT INTO bucketfill_schema (version, name, sha256) "
                                "VALUES (%s, %s, %s)", (m.version, m.name, m.sha256))
            except StoreError:
                raise
            except self._psycopg.Error as err:
                raise self._failed(err, f"applying migration {m.version} ({m.name})") from None
            done.append(m.version)
        return done

    # -- writing

    def upload(self, rig: str, manifest: dict[str, Any], records: Sequence[TrialRecord], *,
               source: str | None = None) -> UploadResult:
        """Store ``records`` (recorded under the data-set ``manifest``) as trials of ``rig``, in
        one transaction; a record's ``trial_id`` is its id in the rig's log. Trials already
        present with the same checksum are counted, not written again.

        Raises :class:`InputError` for a bad rig name, manifest or record (a value implausible
        for the manifest's rig, two records with one id), :class:`UploadConflictError` when the
        store holds another rig kind or one of the trials with other content, and
        :class:`StoreUnavailableError` when the connection fails; in every case nothing of the
        upload is stored.
        """
        rig = check_rig(rig)
        man = _manifest(manifest)
        man_text = _canonical(man)
        man_sha, kind = _sha(man_text), _kind(man)
        rows = []
        seen: set[int] = set()
        for rec in records:
            if not isinstance(rec, TrialRecord):
                raise InputError("upload takes TrialRecords", field="records")
            tid = int(rec.trial_id)
            if tid in seen:
                raise InputError(f"trial {tid} appears twice in the upload", field="trial_id")
            seen.add(tid)
            faults = implausible_values(rec, man)
            if faults:
                raise InputError(f"trial {tid} of rig {rig}: implausible values: "
                                 + "; ".join(faults), field="records")
            if not 0 <= int(rec.seed) < 2**64:
                raise InputError(f"trial {tid}: seed {rec.seed} outside [0, 2^64)", field="seed")
            checksum = trial_checksum(man_sha, tid, rec.seed, rec.drag_depth, rec.drag_lengths,
                                      rec.u, rec.fill_factor, rec.maps)
            rows.append((tid, checksum, rec, json.dumps(rec.meta)))
        written: list[int] = []
        present = 0
        try:
            with self.conn.transaction(), self.conn.cursor() as cur:
                cur.execute("INSERT INTO bucketfill_kind (kind_sha256, kind) VALUES (%s, %s) "
                            "ON CONFLICT (one) DO NOTHING", (_sha(kind), kind))
                cur.execute("SELECT kind FROM bucketfill_kind")
                stored_kind = cur.fetchone()[0]
                if stored_kind != kind:
                    raise UploadConflictError(self._kind_conflict(stored_kind, man, rig),
                                              field="manifest")
                cur.execute("INSERT INTO bucketfill_manifests (sha256, manifest) VALUES (%s, %s)"
                            " ON CONFLICT (sha256) DO NOTHING", (man_sha, man_text))
                cur.execute("SELECT id, manifest FROM bucketfill_manifests WHERE sha256 = %s",
                            (man_sha,))
                manifest_id, stored_text = cur.fetchone()
                if stored_text != man_text:
                    raise DamagedStoreError(f"manifest {manifest_id} of the trial store "
                                            f"{self.url} does not match its SHA-256",
                                            field="store")
                cur.execute("INSERT INTO bucketfill_uploads (rig, source, client_host) "
                            "VALUES (%s, %s, %s) RETURNING id",
                            (rig, source, socket.gethostname()))
                upload_id = cur.fetchone()[0]
                for tid, checksum, rec, meta in rows:
                    maps = np.asarray(rec.maps, dtype=float)
                    cur.execute(
                        "INSERT INTO bucketfill_trials (rig, rig_trial_id, checksum, manifest_id,"
                        " upload_id, seed, drag_depth, drag_lengths, u, fill_factor, n_maps,"
                        " map_rows, map_cols, maps, meta, crc) VALUES (%s, %s, %s, %s, %s, %s,"
                        " %s, %s, %s, %s, %s, %s, %s, %s, %s, %s)"
                        " ON CONFLICT (rig, rig_trial_id) DO NOTHING RETURNING id",
                        (rig, tid, checksum, manifest_id, upload_id, int(rec.seed),
                         float(rec.drag_depth), [float(v) for v in rec.drag_lengths],
                         [float(v) for v in rec.u], float(rec.fill_factor), *maps.shape,
                         _f8(maps), meta, _row_crc(rig, tid, checksum, manifest_id, meta)))
                    new = cur.fetchone()
                    if new is not None:
                        written.append(int(new[0]))
                        continue
                    cur.execute("SELECT id, checksum FROM bucketfill_trials WHERE rig = %s AND "
                                "rig_trial_id = %s", (rig, tid))
                    sid, stored = cur.fetchone()
                    if stored != checksum:
                        raise UploadConflictError(
                            f"trial {tid} of rig {rig} is already in the trial store {self.url} "
                            f"(as trial {sid}) with other content: is this another rig's log? "
                            "upload it under its own --rig name; nothing of this upload was "
                            "stored", field="rig")
                    present += 1
                cur.execute("UPDATE bucketfill_uploads SET written = %s, present = %s "
                            "WHERE id = %s", (len(written), present, upload_id))
        except StoreError:
            raise
        except self._psycopg.Error as err:
            raise self._failed(err, f"the upload of rig {rig}'s trials") from None
        return UploadResult(store=self.url, rig=rig, written=len(written), present=present,
                            ids=written)

    def _kind_conflict(self, stored_kind: str, man: dict[str, Any], rig: str) -> str:
        try:
            stored = json.loads(stored_kind)
        except ValueError:
            return f"the rig kind recorded in the trial store {self.url} is damaged"
        mine = _kind_of(man)
        diff = [k for k in KIND_KEYS if stored.get(k) != mine[k]]
        stored_world = stored.get("world") if isinstance(stored.get("world"), dict) else {}
        diff += [f"world.{k}" for k in KIND_WORLD_FACTS if stored_world.get(k) != mine["world"][k]]
        return (f"rig {rig}'s trials are of another rig kind than the trial store {self.url} "
                f"holds (they differ in {', '.join(diff)}): use a store of their own; nothing "
                "was stored")

    # -- reading

    def trial_keys(self, rigs: Sequence[str] | None = None) -> list[tuple[int, str, int]]:
        """``(store id, rig, rig trial id)`` of every stored trial (of ``rigs`` if given), by
        store id."""
        query = "SELECT id, rig, rig_trial_id FROM bucketfill_trials"
        args: tuple[Any, ...] = ()
        if rigs is not None:
            query += " WHERE rig = ANY(%s)"
            args = ([check_rig(r) for r in rigs],)
        try:
            with self.conn.cursor() as cur:
                cur.execute(query + " ORDER BY id", args)
                return [(int(i), str(r), int(t)) for i, r, t in cur.fetchall()]
        except self._psycopg.Error as err:
            raise self._failed(err, "listing its trials") from None

    def manifests(self, ids: Sequence[int]) -> list[dict[str, Any]]:
        """The distinct manifests of the trials ``ids``, in the order of their first trial."""
        try:
            with self.conn.cursor() as cur:
                cur.execute("SELECT m.id, m.sha256, m.manifest, min(t.id) FROM "
                            "bucketfill_manifests m JOIN bucketfill_trials t ON "
                            "t.manifest_id = m.id WHERE t.id = ANY(%s) GROUP BY m.id "
                            "ORDER BY min(t.id)", (list(ids),))
                rows = cur.fetchall()
        except self._psycopg.Error as err:
            raise self._failed(err, "reading its manifests") from None
        out = []
        for mid, sha, text, _ in rows:
            if _sha(text) != sha:
                raise DamagedStoreError(f"manifest {mid} of the trial store {self.url} does not "
                                        "match its SHA-256", field="store")
            out.append(json.loads(text))
        return out

    def records(self, ids: Sequence[int]) -> list[TrialRecord]:
        """The trials ``ids`` (store ids) as data-set records, in that order, each verified
        (:class:`DamagedStoreError` names the first damaged one; :class:`InputError` an id that
        is not stored)."""
        wanted = [int(i) for i in ids]
        try:
            with self.conn.cursor() as cur:
                cur.execute(f"SELECT {_TRIAL_COLUMNS}, (SELECT sha256 FROM bucketfill_manifests "
                            "m WHERE m.id = t.manifest_id) FROM bucketfill_trials t "
                            "WHERE id = ANY(%s)", (wanted,))
                rows = {int(r[0]): r for r in cur.fetchall()}
        except self._psycopg.Error as err:
            raise self._failed(err, "reading trials") from None
        missing = [i for i in wanted if i not in rows]
        if missing:
            raise InputError(f"no trial {missing[0]} in the trial store {self.url}",
                             field="trial_id")
        return [self._record(rows[i]) for i in wanted]

    def _record(self, row: Sequence[Any]) -> TrialRecord:
        (sid, rig, rtid, checksum, manifest_id, seed, drag_depth, drag_lengths, u, fill,
         n_maps, rows, cols, blob, meta, crc, manifest_sha) = row
        what = f"trial {sid} (rig {rig}, trial {rtid}) of the trial store {self.url}"
        try:
            maps = np.frombuffer(bytes(blob), dtype="<f8").reshape(n_maps, rows, cols)
            lengths = np.asarray(drag_lengths, dtype=float)
            action = np.asarray(u, dtype=float)
            ok = crc == _row_crc(rig, rtid, checksum, manifest_id, meta) and \
                manifest_sha is not None and checksum == trial_checksum(
                    manifest_sha, rtid, int(seed), drag_depth, lengths, action, fill, maps)
            meta_obj = json.loads(meta)
        except (TypeError, ValueError):
            raise DamagedStoreError(f"{what} is damaged: its values do not decode",
                                    field="store") from None
        if not ok or not isinstance(meta_obj, dict):
            raise DamagedStoreError(f"{what} is damaged: the stored row does not match its "
                                    "checksum", field="store")
        try:
            return TrialRecord(trial_id=int(sid), seed=int(seed), drag_depth=float(drag_depth),
                               drag_lengths=lengths, maps=maps.copy(), u=action,
                               fill_factor=float(fill), meta=meta_obj)
        except InputError as err:
            raise DamagedStoreError(f"{what} is damaged: {err.message}", field="store") from None

    def dataset(self, rigs: Sequence[str] | None = None) -> StoreDataset:
        """The stored trials (of ``rigs`` if given) as a training data set (a snapshot of the
        trials stored now)."""
        return StoreDataset(self, rigs=rigs)


class StoreDataset:
    """The trials of a central store read as a trial data set: the reading interface of
    :class:`bucketfill.core.trials.TrialDataset` (``manifest``, ``map_shape``, ``drag_step``,
    ``scoop_box``, ``len``, iteration and indexing in store order, ``to_scoop_data``,
    ``all_maps``). A record's ``trial_id`` is its store id; :attr:`origins` gives each one's
    (rig, rig trial id). The set is the trials stored when it was made; iteration opens its own
    connection, so the object outlives the store it came from.

    ``manifest`` is the trials' data-set manifest when they share one (the same as the directory
    that ``bucketfill-edge export`` writes from the same log), else :func:`fleet_manifest`.
    """

    def __init__(self, store: CentralStore | str, rigs: Sequence[str] | None = None) -> None:
        self._url: str | None = None
        if isinstance(store, str):
            with CentralStore(store) as opened:
                self._init(opened, rigs)
            self._url = store
        else:
            self._init(store, rigs)

    def _init(self, store: CentralStore, rigs: Sequence[str] | None) -> None:
        self.source = store.url
        self._store = store
        keys = store.trial_keys(rigs)
        if not keys:
            who = "" if rigs is None else f" of rig(s) {', '.join(rigs)}"
            raise InputError(f"the trial store {store.url} holds no trials{who}", field="data")
        self.ids = [k[0] for k in keys]
        self.origins = [(k[1], k[2]) for k in keys]
        self.manifest = fleet_manifest(store.manifests(self.ids))
        spec = self.manifest["depth_map"]
        self.map_shape = (int(spec["rows"]), int(spec["cols"]))

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def drag_step(self) -> float:
        """The data set's drag step d (m)."""
        return float(self.manifest["drag_step"])

    @property
    def scoop_box(self) -> np.ndarray:
        """The scoop-action box (3, 2) (m)."""
        return np.asarray(self.manifest["scoop_box"], dtype=float)

    def _batches(self, ids: list[int]) -> Iterator[TrialRecord]:
        if self._url is None:
            for i in range(0, len(ids), READ_BATCH):
                yield from self._store.records(ids[i:i + READ_BATCH])
            return
        with CentralStore(self._url) as store:
            for i in range(0, len(ids), READ_BATCH):
                yield from store.records(ids[i:i + READ_BATCH])

    def __iter__(self) -> Iterator[TrialRecord]:
        return self._batches(self.ids)

    def __getitem__(self, i: int) -> TrialRecord:
        return next(self._batches([self.ids[i]]))

    def to_scoop_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """D_s: maps before the scoop (n, H, W), scoop actions U (n, 3), fills y (n,)."""
        return scoop_data(self, self.map_shape)

    def all_maps(self) -> np.ndarray:
        """Every depth map of every trial (N, H, W), for fitting the encoder."""
        return stacked_maps(self, self.map_shape)


def open_trials(source: str) -> Any:
    """The trial data set at ``source``: a :class:`StoreDataset` for a ``postgresql://`` URL,
    else a :class:`bucketfill.core.trials.TrialDataset` of the directory."""
    if is_store_url(source):
        return StoreDataset(source)
    from bucketfill.core.trials import TrialDataset

    return TrialDataset(source)

