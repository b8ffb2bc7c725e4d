"""The on-disk trial data set (written by ``bucketfill sim collect`` and the edge client's
export, read by training).

A data set is a directory::

    DIR/
      dataset.json       the manifest (JSON object, written once, atomically):
                           {"format": "bucketfill-trials", "version": 1,
                            "seed": int | null, "world": {...} (the simulator's parameters,
                              or a rig's notes with its density, stroke, scoop angles and
                              depths: bucketfill.core.rig.RigSpec.manifest),
                            "scoop_box": [[min, max]] * 3 (m), "drag_step": d (m),
                            "depth_map": DepthMapSpec.to_dict(), "bucket": BucketGeometry.to_dict()}
      trials/000017.npz  one file per finished trial (numpy savez, no pickle):
                           maps (k+1, H, W) float64: depth maps (m, height above the bucket
                             centre) observed after penetration and after each drag step,
                           drag_lengths (k,) (m), u (3,) (m), scalars trial_id, seed,
                           drag_depth (m), fill_factor (fraction), meta (JSON text)
      index.jsonl        one JSON line per finished trial, appended after its .npz:
                           {"trial_id", "seed", "file", "fill_factor", "n_steps", "sha256"}

Append safety: the .npz is written to a temporary name, fsync'd and ``os.replace``'d into
place; only then is its index line appended and fsync'd. A crash therefore loses at most the
trial in progress: a trial without an index line is not part of the data set (its file is
overwritten on resume), and a truncated last index line (no newline or bad JSON) is dropped and
rewritten when the writer reopens the directory. Trial ``i`` of a seeded collection uses
``trial_seed(seed, i)``, so a resumed collection produces exactly the trials an uninterrupted
one would.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bucketfill.core.errors import InputError

FORMAT = "bucketfill-trials"
VERSION = 1
MANIFEST = "dataset.json"
INDEX = "index.jsonl"
TRIALS = "trials"
_MANIFEST_KEYS = ("world", "scoop_box", "drag_step", "depth_map", "bucket")


def trial_seed(seed: int, trial_id: int) -> int:
    """The seed of trial ``trial_id`` of a collection seeded ``seed`` (a 63-bit integer)."""
    if seed < 0 or trial_id < 0:
        raise InputError("seed and trial_id must be non-negative", field="seed")
    state = np.random.SeedSequence([int(seed), int(trial_id)]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1]))


@dataclass
class TrialRecord:
    """One excavation trial: penetrate, ``k`` drag steps, one scoop, one weighing.

    - ``maps`` (k+1, H, W): depth maps (m) after penetration and after each drag step; the last
      one is the soil state before the scoop.
    - ``drag_lengths`` (k,): the length of each drag step (m).
    - ``u`` (3,): the scoop action (m); ``fill_factor``: measured fill (fraction).
    - ``drag_depth``: penetration depth (m); ``meta``: JSON-ready extras.
    """

    trial_id: int
    seed: int
    drag_depth: float
    drag_lengths: np.ndarray
    maps: np.ndarray
    u: np.ndarray
    fill_factor: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.drag_lengths = np.asarray(self.drag_lengths, dtype=float).reshape(-1)
        self.maps = np.asarray(self.maps, dtype=float)
        self.u = np.asarray(self.u, dtype=float)
        if int(self.trial_id) < 0:
            raise InputError("trial_id must be >= 0", field="trial_id")
        if self.maps.ndim != 3 or self.maps.shape[0] != len(self.drag_lengths) + 1:
            raise InputError(
                f"maps must be (k+1, H, W) for k={len(self.drag_lengths)} drag steps, got "
                f"{self.maps.shape}", field="maps")
        if self.u.shape != (3,):
            raise InputError(f"u must have shape (3,), got {self.u.shape}", field="u")
        for name, arr in (("maps", self.maps), ("u", self.u), ("drag_lengths", self.drag_lengths)):
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{name} must be finite", field=name)
        if np.any(self.drag_lengths <= 0):
            raise InputError("drag lengths must be > 0", field="drag_lengths")
        if not np.isfinite(self.fill_factor) or not np.isfinite(self.drag_depth):
            raise InputError("fill_factor and drag_depth must be finite", field="fill_factor")
        try:
            json.dumps(self.meta)
        except (TypeError, ValueError) as exc:
            raise InputError(f"meta must be JSON-serialisable: {exc}", field="meta") from exc

    @property
    def n_steps(self) -> int:
        """Number of drag steps k."""
        return len(self.drag_lengths)


#: Plausibility limits of logged trial values. Each lies far outside any real trial of the rig,
#: so a value beyond it is a sensor, logging or storage fault, not soil:
#: the largest |height| (m) of a depth-map cell above or below the bucket centre,
PLAUSIBLE_HEIGHT_M = 1.0
#: the largest penetration depth or total drag (m) when the world records no depth_max/stroke,
PLAUSIBLE_LENGTH_M = 2.0
#: the fill-factor range (fraction of the struck capacity; a weighing may read a little below
#: its tare),
PLAUSIBLE_FILL = (-0.5, 3.0)
#: and the slack (m) on the scoop box, the stroke and the depth range.
PLAUSIBLE_SLACK_M = 1e-6


def implausible_values(record: TrialRecord, manifest: dict[str, Any]) -> list[str]:
    """What in ``record`` cannot come from the rig that ``manifest`` describes (empty: nothing).

    Checked: the depth maps have the manifest's grid shape and every cell within
    ±:data:`PLAUSIBLE_HEIGHT_M`; the scoop action lies in the manifest's scoop box; the
    penetration depth lies in [0, world depth_max] and the drag lengths add up to at most the
    world's stroke (:data:`PLAUSIBLE_LENGTH_M` where the world records neither); the fill factor
    lies in :data:`PLAUSIBLE_FILL`. Units: metres, fill factor as a fraction.
    """
    faults: list[str] = []
    tol = PLAUSIBLE_SLACK_M
    try:
        spec = manifest["depth_map"]
        shape = (int(spec["rows"]), int(spec["cols"]))
        box = np.asarray(manifest["scoop_box"], dtype=float).reshape(3, 2)
    except (KeyError, TypeError, ValueError):
        return ["its data-set manifest lacks a depth-map grid or a scoop box"]
    world = manifest.get("world") if isinstance(manifest.get("world"), dict) else {}

    def limit(key: str) -> float:
        v = world.get(key) if isinstance(world, dict) else None
        if isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) and v > 0:
            return float(v)
        return PLAUSIBLE_LENGTH_M

    maps = record.maps
    if maps.shape[1:] != shape:
        faults.append(f"depth maps of {maps.shape[1]}×{maps.shape[2]} cells, the rig's are "
                      f"{shape[0]}×{shape[1]}")
    elif maps.size and float(np.max(np.abs(maps))) > PLAUSIBLE_HEIGHT_M:
        k, i, j = np.unravel_index(int(np.argmax(np.abs(maps))), maps.shape)
        faults.append(f"depth map {k} cell ({i}, {j}) is {float(maps[k, i, j]):.6g} m from the "
                      f"bucket centre (at most {PLAUSIBLE_HEIGHT_M:g} m)")
    if np.any(record.u < box[:, 0] - tol) or np.any(record.u > box[:, 1] + tol):
        faults.append(f"scoop action {np.round(record.u, 6).tolist()} m outside the rig's box "
                      f"{box.tolist()}")
    depth_max = limit("depth_max")
    if not 0.0 <= record.drag_depth <= depth_max + tol:
        faults.append(f"penetration depth {record.drag_depth:.6g} m outside [0, {depth_max:g}]")
    stroke = limit("stroke")
    total = float(np.sum(record.drag_lengths))
    if total > stroke + tol:
        faults.append(f"drag steps add up to {total:.6g} m, more than the stroke {stroke:g} m")
    lo, hi = PLAUSIBLE_FILL
    if not lo <= record.fill_factor <= hi:
        faults.append(f"fill factor {record.fill_factor:.6g} outside [{lo:g}, {hi:g}]")
    return faults


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _read_manifest(path: Path) -> dict[str, Any]:
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError as exc:
        raise InputError(f"{path} is not a trial data set (no {MANIFEST})", field="path") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"{path / MANIFEST} is not valid JSON: {exc}", field="path") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InputError(f"{path / MANIFEST} is not a {FORMAT} manifest", field="path")
    if manifest.get("version") != VERSION:
        raise InputError(f"unsupported data-set version {manifest.get('version')}",
                         field="version")
    return manifest


def _read_index(path: Path) -> tuple[list[dict[str, Any]], int]:
    """Good index entries and the byte length of the good prefix of the index file."""
    entries: list[dict[str, Any]] = []
    good = 0
    try:
        data = (path / INDEX).read_bytes()
    except FileNotFoundError:
        return entries, 0
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            break  # truncated last line
        try:
            entry = json.loads(data[pos:nl])
        except json.JSONDecodeError:
            break
        if not isinstance(entry, dict) or "trial_id" not in entry or "file" not in entry:
            break
        entries.append(entry)
        pos = nl + 1
        good = pos
    return entries, good


def make_manifest(*, world: dict[str, Any], scoop_box: object, drag_step: float,
                  depth_map: dict[str, Any], bucket: dict[str, Any],
                  seed: int | None) -> dict[str, Any]:
    """Build a manifest dictionary (see the module docstring)."""
    box = np.asarray(scoop_box, dtype=float)
    if box.shape != (3, 2):
        raise InputError(f"scoop_box must be (3, 2), got {box.shape}", field="scoop_box")
    return {"format": FORMAT, "version": VERSION, "seed": seed, "world": world,
            "scoop_box": box.tolist(), "drag_step": float(drag_step), "depth_map": depth_map,
            "bucket": bucket}


class TrialWriter:
    """Appends trials to a data-set directory; creates it with ``manifest`` if new.

    Reopening an existing directory requires the same manifest (else InputError: a data set
    never mixes worlds); a truncated last index line is cut off.
    """

    def __init__(self, path: str | os.PathLike[str], manifest: dict[str, Any]) -> None:
        self.path = Path(path)
        for key in _MANIFEST_KEYS:
            if key not in manifest:
                raise InputError(f"manifest lacks {key!r}", field="manifest")
        manifest = {**manifest, "format": FORMAT, "version": VERSION}
        manifest = json.loads(json.dumps(manifest))
        if self.path.exists() and not self.path.is_dir():
            raise InputError(f"trial data set {self.path} exists and is not a directory",
                             field="out")
        try:
            (self.path / TRIALS).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create the trial data set {self.path}: "
                             f"{exc.strerror or exc}", field="out") from None
        if (self.path / MANIFEST).exists():
            existing = _read_manifest(self.path)
            if existing != manifest:
                diff = sorted(k for k in set(existing) | set(manifest)
                              if existing.get(k) != manifest.get(k))
                hint = ""
                if "exploration" in diff:  # the design: say which, so the user can match it
                    old_design = existing.get("exploration") or (
                        "the one before designs were recorded (no focus: --focus-share 0)")
                    new_design = manifest.get("exploration") or "that one"
                    hint = (f"; its exploration design is {old_design}, this collection asks "
                            f"{new_design}: collect with its design or into another folder")
                raise InputError(f"{self.path} holds a data set with a different manifest "
                                 f"(differs in {diff}){hint}", field="manifest")
        else:
            tmp = self.path / (MANIFEST + ".tmp")
            with open(tmp, "w") as fh:
                json.dump(manifest, fh, indent=1, sort_keys=True)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path / MANIFEST)
            _fsync_dir(self.path)
        self.manifest = manifest
        entries, good = _read_index(self.path)
        index = self.path / INDEX
        if index.exists() and index.stat().st_size != good:
            with open(index, "r+b") as fh:
                fh.truncate(good)
                fh.flush()
                os.fsync(fh.fileno())
        self._done = {int(e["trial_id"]) for e in entries}

    def completed_ids(self) -> set[int]:
        """The trial ids already in the data set."""
        return set(self._done)

    def append(self, record: TrialRecord) -> None:
        """Write ``record`` durably; raises InputError for a duplicate id or a wrong map shape."""
        if not isinstance(record, TrialRecord):
            raise InputError("append takes a TrialRecord", field="record")
        tid = int(record.trial_id)
        if tid in self._done:
            raise InputError(f"trial {tid} is already in {self.path}", field="trial_id")
        spec = self.manifest["depth_map"]
        shape = (int(spec["rows"]), int(spec["cols"]))
        if record.maps.shape[1:] != shape:
            raise InputError(f"maps are {record.maps.shape[1:]}, the data set's are {shape}",
                             field="maps")
        buf = io.BytesIO()
        np.savez(buf, maps=record.maps, drag_lengths=record.drag_lengths, u=record.u,
                 trial_id=np.int64(tid), seed=np.uint64(record.seed),
                 drag_depth=np.float64(record.drag_depth),
                 fill_factor=np.float64(record.fill_factor),
                 meta=np.array(json.dumps(record.meta)))
        payload = buf.getvalue()
        name = f"{TRIALS}/{tid:06d}.npz"
        tmp = self.path / (name + ".tmp")
        with open(tmp, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path / name)
        _fsync_dir(self.path / TRIALS)
        line = json.dumps({"trial_id": tid, "seed": int(record.seed), "file": name,
                           "fill_factor": float(record.fill_factor),
                           "n_steps": record.n_steps,
                           "sha256": hashlib.sha256(payload).hexdigest()}) + "\n"
        with open(self.path / INDEX, "ab") as fh:
            fh.write(line.encode())
            fh.flush()
            os.fsync(fh.fileno())
        self._done.add(tid)


class TrialDataset:
    """Read a trial data set directory: iterate :class:`TrialRecord` in index order."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.manifest = _read_manifest(self.path)
        self.entries, _ = _read_index(self.path)
        spec = self.manifest["depth_map"]
        self.map_shape = (int(spec["rows"]), int(spec["cols"]))

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def drag_step(self) -> float:
        """The data set's drag step d (m)."""
        return float(self.manifest["drag_step"])

    @property
    def scoop_box(self) -> np.ndarray:
        """The scoop-action box (3, 2) (m)."""
        return np.asarray(self.manifest["scoop_box"], dtype=float)

    def _load(self, entry: dict[str, Any]) -> TrialRecord:
        file = self.path / str(entry["file"])
        try:
            payload = file.read_bytes()
        except FileNotFoundError as exc:
            raise InputError(f"trial file {file} listed in the index is missing",
                             field="path") from exc
        if "sha256" in entry and hashlib.sha256(payload).hexdigest() != entry["sha256"]:
            raise InputError(f"trial file {file} does not match its checksum", field="path")
        with np.load(io.BytesIO(payload), allow_pickle=False) as z:
            return TrialRecord(
                trial_id=int(z["trial_id"]), seed=int(z["seed"]),
                drag_depth=float(z["drag_depth"]), drag_lengths=z["drag_lengths"],
                maps=z["maps"], u=z["u"], fill_factor=float(z["fill_factor"]),
                meta=json.loads(str(z["meta"])))

    def __iter__(self) -> Iterator[TrialRecord]:
        for entry in self.entries:
            yield self._load(entry)

    def __getitem__(self, i: int) -> TrialRecord:
        return self._load(self.entries[i])

    def to_scoop_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """D_s: maps before the scoop (n, H, W), scoop actions U (n, 3), fills y (n,)."""
        return scoop_data(self, self.map_shape)

    def all_maps(self) -> np.ndarray:
        """Every depth map of every trial (N, H, W), for fitting the encoder."""
        return stacked_maps(self, self.map_shape)


def scoop_data(records: Iterable[TrialRecord], map_shape: tuple[int, int]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """D_s of ``records``: maps before the scoop (n, H, W), scoop actions U (n, 3), fills y (n,)."""
    maps, us, ys = [], [], []
    for rec in records:
        maps.append(rec.maps[-1])
        us.append(rec.u)
        ys.append(rec.fill_factor)
    h, w = map_shape
    return (np.asarray(maps).reshape(-1, h, w), np.asarray(us).reshape(-1, 3),
            np.asarray(ys, dtype=float))


def stacked_maps(records: Iterable[TrialRecord], map_shape: tuple[int, int]) -> np.ndarray:
    """Every depth map of every trial in ``records`` (N, H, W), for fitting the encoder."""
    h, w = map_shape
    maps = [rec.maps for rec in records]
    return np.concatenate(maps).reshape(-1, h, w) if maps else np.zeros((0, h, w))
