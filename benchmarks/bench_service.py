"""Benchmark of the model service: the full-stroke decision, in process and over real HTTP.

The decision the excavator asks for at the start of a drag: ``/v1/decide-transition`` with
``remaining_stroke`` 0.36 m (12 drag options of 0.03 m) and the default samples (no ``samples``
field), on a bundle set trained by ``bucketfill train`` at its defaults (fill n = 250, soil
n = 1000 per component) from 400 simulator trials (``bucketfill sim collect``). The requests
cycle through ``STATES`` states, the same ones in process and over HTTP: by default
(``--states recorded``) the first request of closed-loop episodes on the simulated rig, as the
dig loop sends it right after the penetration (nothing dragged, the whole stroke ahead) at the
targets 0.40 / 0.65 / 0.95; ``--states loop``: every decision of closed-loop episodes (two per
target) as the dig loop sends them, the first of each drag and all that follow with the stroke
left (not only full strokes: what the loop waits for over a dig); ``--states training``: rows of
the fill model's training data with their arm state (dragged up to the stroke, a combination
with the full stroke ahead that the dig loop never sends) at target 0.65, the earlier
benchmark's states.

For every decision path the service can be set to (``BUCKETFILL_DECISION_SAMPLER``,
``_HESSIAN``, ``_WARM_START`` and ``_STARTS``, i.e. ``ControlSettings.sampler``, ``.hessian``,
``.warm_start`` and ``.starts``): the path the issue timed (importance sampling,
forward-difference Hessians, option warm starts, training-sample starts: the reference of the
ratios), then the defaults and each other sampler, warm start and starts one at a time, the
benchmark, in the same run:

- times ``ControllerBundle.decide_transition`` in this process (one torch thread);
- starts ``bucketfill serve`` (real uvicorn, the way users start it) on a free loopback port
  with that path and its default settings otherwise (one torch thread per request beside
  other model work; a request whose work runs alone takes ``--solo-threads``, default the
  service's: 1, the rule off), and times the same requests from a
  separate load process at concurrency 1, 4 and 8 (threads, one keep-alive connection each;
  a client refused with 503 waits its ``Retry-After``): p50 / p95 / p99 latency of the
  decisions (200 answers), decisions per second, errors (any other answer, by code; ``n``
  counts both);
- counts on the ``STATES`` soil states how often the path decides as the reference does.

Each fresh server first gets one untimed pass over the states (as the in-process path is warmed
before it is timed), whose slowest and median request are printed: with amortised starts the
first request at each target solves that target's start table once (a few tenths of a second),
which the timed steady state does not include.

Ratios are against the reference measured in the same run. The OpenAPI example request
(remaining stroke 0.06 m, samples 16) is an extra row at concurrency 1 on the last server, and
so are the light endpoints (a one-item predict, optimise-scoop) in process and over HTTP, with
the HTTP overhead at the median.

Goals (issue 12, 2 cores): full stroke over HTTP p99 <= 33 ms at concurrency 1 (a camera
frame); at concurrency 8 >= 30 decisions/s, p99 <= 300 ms, no errors.

    python benchmarks/bench_service.py [--model-dir DIR] [--requests N] [--max-seconds S]
                                       [--paths importance:fd:option:training,...]
                                       [--states recorded|training]

Without ``--model-dir`` the bundle set is built once (collect + train, a few minutes on 2
cores) and cached under ``$BUCKETFILL_BENCH_CACHE`` (default ``~/.cache/bucketfill-bench``);
``--fresh`` rebuilds it (do so after a change to training or the simulator).
"""

from __future__ import annotations

import argparse
import http.client
import json
import multiprocessing as mp
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
FULL_STROKE_M = 0.36
TARGET_FILL = 0.65
STATES = 16
CONCURRENCY = (1, 4, 8)
N_TRIALS = 400  # the demo's and the closed-loop study's training set
GOAL_C1_P99_MS = 33.0
GOAL_C8_RATE = 30.0
GOAL_C8_P99_MS = 300.0


# --------------------------------------------------------------------------- the bundle set
def default_bundle_root(fresh: bool = False) -> Path:
    """The benchmark's bundle root: 400 simulator trials (seed 0) and ``bucketfill train`` at
    its defaults, built with the commands users run and cached (see the module docstring; a
    cached set that no longer loads is rebuilt)."""
    cache = Path(os.environ.get("BUCKETFILL_BENCH_CACHE",
                                Path.home() / ".cache" / "bucketfill-bench"))
    base = cache / f"trials{N_TRIALS}-seed0-train-defaults"
    root = base / "bundles"
    if fresh and base.exists():
        shutil.rmtree(base)
    if root.is_dir() and any(root.glob("*/*/manifest.json")):
        try:
            created = load_first_bundle(root).manifest.get("created_at")
            print(f"bundle set: {root} (cached, created {created}; --fresh rebuilds it)")
            return root
        except Exception as exc:  # any failure to load means: build it again
            print(f"cached bundle set {root} does not load ({exc}); building it again")
    base.mkdir(parents=True, exist_ok=True)
    if root.exists():
        shutil.rmtree(root)
    cli = [sys.executable, "-m", "bucketfill.cli"]
    t0 = time.perf_counter()
    if not (base / "trials").exists():
        subprocess.run([*cli, "sim", "collect", "--trials", str(N_TRIALS), "--seed", "0",
                        "--out", str(base / "trials"), "--no-progress"], check=True)
    subprocess.run([*cli, "train", "--data", str(base / "trials"), "--out", str(root),
                    "--name", "bench"], check=True)
    print(f"bundle set: {root} (collected and trained in {time.perf_counter() - t0:.0f} s)")
    return root


def load_first_bundle(model_dir: Path, settings: Any = None) -> Any:
    """The active (newest) version of the first bundle set under ``model_dir``."""
    from bucketfill.models.bundleset import ControllerBundle, find_bundle_sets

    sets = find_bundle_sets(model_dir)
    if not sets:
        raise SystemExit(f"no bundle sets under {model_dir}")
    return ControllerBundle.load(sets[sorted(sets)[0]][-1], settings=settings)


def decision_bodies(bundle: Any, n: int = STATES, stroke: float = FULL_STROKE_M
                    ) -> list[dict[str, Any]]:
    """``n`` full-stroke request bodies: soil state (and arm state) of evenly spaced rows of the
    fill model's training data, target 0.65, no ``samples`` (the default)."""
    X = np.asarray(bundle.fill_model.train_X, dtype=float)
    n_s = len(bundle.soil_names)
    rows = np.linspace(0, len(X) - 1, n).round().astype(int)
    bodies = []
    for r in rows:
        body: dict[str, Any] = {"soil_state": [float(v) for v in X[r, :n_s]],
                                "target_fill": TARGET_FILL, "remaining_stroke": stroke}
        if bundle.needs_proprio:
            body["penetration_depth"] = float(X[r, n_s])
            body["dragged_length"] = float(X[r, n_s + 1])
        bodies.append(body)
    return bodies


LOOP_EPISODES = 2
"""``--states loop``: closed-loop episodes per target whose every decision is a request."""


def recorded_bodies(bundle: Any, n: int = STATES, every: bool = False
                    ) -> list[dict[str, Any]]:
    """``n`` full-stroke request bodies as the dig loop sends them: the first decide-transition
    request of closed-loop episodes on the simulated rig (after the penetration: nothing
    dragged yet, the whole stroke ahead), at the targets 0.40, 0.65 and 0.95 in turn, recorded
    with the bundle's own controller (``bench_decision.record_requests``); ``every``: all the
    requests of ``LOOP_EPISODES`` episodes per target instead (``n`` unused)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_decision import record_requests

    if every:
        chosen = record_requests(bundle, LOOP_EPISODES)
    else:
        chosen = [r for r in record_requests(bundle, -(-n // 3)) if r.dragged == 0.0][:n]
    bodies = []
    for r in chosen:
        body: dict[str, Any] = {"soil_state": r.soil_state, "target_fill": r.target,
                                "remaining_stroke": r.remaining_stroke}
        if r.depth is not None and bundle.needs_proprio:
            body["penetration_depth"] = r.depth
            body["dragged_length"] = r.dragged
        bodies.append(body)
    return bodies


def decide_in_process(bundle: Any, body: dict[str, Any]) -> Any:
    """The bundle call the service makes for ``body``."""
    arm = ({"depth": body["penetration_depth"], "dragged": body["dragged_length"]}
           if "penetration_depth" in body else {})
    return bundle.decide_transition(np.asarray(body["soil_state"])[None], body["target_fill"],
                                    body["remaining_stroke"], k=body.get("samples"), **arm)


@dataclass(frozen=True)
class DecisionPath:
    """One way the service can decide: ``ControlSettings`` fields, each set in the server by
    its ``BUCKETFILL_DECISION_<FIELD>`` setting."""

    fields: tuple[tuple[str, str], ...]

    @classmethod
    def of(cls, **fields: str) -> DecisionPath:
        return cls(tuple(fields.items()))

    @property
    def label(self) -> str:
        return ", ".join(v for _, v in self.fields)

    def control(self) -> Any:
        from bucketfill.models.control import ControlSettings

        return ControlSettings(**dict(self.fields))  # type: ignore[arg-type]

    def env(self) -> dict[str, str]:
        return {f"BUCKETFILL_DECISION_{k.upper()}": v for k, v in self.fields}


REFERENCE = DecisionPath.of(sampler="importance", hessian="fd", warm_start="option",
                            starts="training")
"""The path the issue timed: importance sampling, forward-difference Hessians, the samples
started at their option's optimum, every scoop problem multi-started from training samples."""

FIELDS = ("sampler", "hessian", "warm_start", "starts", "engine", "quadrature_rule")
"""The fields of ``--paths`` SAMPLER:HESSIAN[:WARM_START[:STARTS[:ENGINE[:RULE]]]]."""


def decision_paths() -> list[DecisionPath]:
    """The reference first, then the defaults, each sampler at the default of everything else,
    and each other value of every further choice the service exposes (a ``ControlSettings``
    field of a ``Literal`` type with a ``decision_<field>`` service setting, e.g. a fast path),
    one at a time with the rest at the defaults."""
    from bucketfill.models.control import ControlSettings
    from bucketfill.service.settings import ServiceSettings

    hints = typing.get_type_hints(ControlSettings)
    defaults = ControlSettings()
    extra = [name for name in hints
             if name not in ("sampler", "hessian") and f"decision_{name}" in
             ServiceSettings.model_fields and typing.get_args(hints[name])]
    base = {"sampler": defaults.sampler, "hessian": defaults.hessian,
            **{n: getattr(defaults, n) for n in extra}}
    paths = [REFERENCE, DecisionPath.of(**base)]
    for name in ("sampler", *extra):
        for value in typing.get_args(hints[name]):
            path = DecisionPath.of(**{**base, name: value})
            if path not in paths:
                paths.append(path)
    return paths


# --------------------------------------------------------------------------- the server
def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


READY_IN_A_ROW = 20
""":func:`start_server` with several workers: /readyz answers 200 this many times per worker in a
row before the server counts as ready."""


def start_server(model_dir: Path, env: dict[str, str] | None = None,
                 timeout_s: float = 180.0) -> tuple[subprocess.Popen[bytes], str]:
    """Start ``bucketfill serve`` on a free loopback port (its settings from ``env``, the
    ``BUCKETFILL_*`` variables) and wait until it is ready; return (process, base URL)."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "bucketfill.cli", "serve", "--model-dir", str(model_dir),
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        env={**os.environ, **(env or {})},
    )
    url = f"http://127.0.0.1:{port}"
    merged = {**os.environ, **(env or {})}
    # with several workers one /readyz answer is one worker's: every connection is accepted
    # by whichever worker takes it first, so ready means this many 200s in a row, each on a
    # new connection (a worker still loading answers 503 not_ready)
    workers = int(merged.get("BUCKETFILL_WORKERS") or 1)
    needed = READY_IN_A_ROW * workers if workers > 1 else 1
    in_a_row = 0
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"bucketfill serve exited with {proc.returncode}")
        try:
            in_a_row = in_a_row + 1 if request(url, "GET", "/readyz", timeout=2)[0] == 200 else 0
        except OSError:
            in_a_row = 0
        if in_a_row >= needed:
            return proc, url
        time.sleep(0.2 if in_a_row == 0 else 0.01)
    proc.kill()
    raise RuntimeError(f"bucketfill serve was not ready within {timeout_s:g} s")


def server_env(items: list[str]) -> dict[str, str]:
    """``BUCKETFILL_*`` variables from ``--env NAME=VALUE`` items (NAME a service setting)."""
    env = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq or not name.strip():
            raise SystemExit(f"--env wants NAME=VALUE (a service setting), got {item!r}")
        env[f"BUCKETFILL_{name.strip().upper()}"] = value
    return env


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def request(url: str, method: str, path: str, body: bytes | None = None,
            timeout: float = 60.0, conn: http.client.HTTPConnection | None = None
            ) -> tuple[int, bytes, dict[str, str]]:
    """One request (on ``conn`` when given, kept alive); (status, body, headers)."""
    own = conn is None
    if conn is None:
        host, port = url.removeprefix("http://").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=timeout)
    try:
        headers = {"content-type": "application/json"} if body is not None else {}
        conn.request(method, path, body=body, headers=headers)
        resp = conn.getresponse()
        data = resp.read()
        return resp.status, data, {k.lower(): v for k, v in resp.getheaders()}
    finally:
        if own:
            conn.close()


def error_code(status: int, data: bytes) -> str:
    """The service's error code of an answer (or the status)."""
    try:
        return str(json.loads(data)["error"]["code"])
    except (ValueError, KeyError, TypeError):
        return str(status)


def rss_mb(pid: int) -> float:
    """Resident memory (MB) of process ``pid`` and its children."""
    total = 0.0
    pids = [pid]
    children = Path(f"/proc/{pid}/task/{pid}/children")
    if children.exists():
        pids += [int(p) for p in children.read_text().split()]
    for p in pids:
        try:
            status = Path(f"/proc/{p}/status").read_text()
        except OSError:
            continue
        if "VmRSS:" in status:
            total += int(status.split("VmRSS:")[1].split()[0]) / 1024
    return total


# --------------------------------------------------------------------------- the load process
def _load(url: str, path: str, bodies: list[bytes], n: int, concurrency: int,
          max_seconds: float, out: Any) -> None:
    """Send requests (cycling through ``bodies``) from ``concurrency`` threads, one keep-alive
    connection each, until ``n`` decisions (200 answers) or ``max_seconds``; a client refused
    with 503 and ``Retry-After`` waits that long, as the contract asks. Put (latencies of the
    decisions s, wall s, error codes)."""
    host, port = url.removeprefix("http://").split(":")
    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    sent = [0]
    stop_at = [0.0]

    def worker(i: int) -> None:
        conn = http.client.HTTPConnection(host, int(port), timeout=120)
        request(url, "POST", path, bodies[i % len(bodies)], conn=conn)  # warm the connection
        barrier.wait()
        while time.perf_counter() < stop_at[0]:
            with lock:
                if len(latencies) >= n:
                    break
                j = sent[0]
                sent[0] += 1
            t0 = time.perf_counter()
            retry = None
            try:
                status, data, headers = request(url, "POST", path, bodies[j % len(bodies)],
                                                conn=conn)
                code = None if status == 200 else error_code(status, data)
                retry = headers.get("retry-after") if status == 503 else None
            except OSError as exc:
                code = type(exc).__name__
                conn.close()
                conn = http.client.HTTPConnection(host, int(port), timeout=120)
            dt = time.perf_counter() - t0
            with lock:
                if code is None:
                    latencies.append(dt)
                else:
                    errors.append(code)
            if retry is not None:
                time.sleep(min(float(retry), max(stop_at[0] - time.perf_counter(), 0.0)))
        conn.close()

    barrier = threading.Barrier(concurrency + 1)
    threads = [threading.Thread(target=worker, args=(i,)) for i in range(concurrency)]
    for t in threads:
        t.start()
    stop_at[0] = time.perf_counter() + max_seconds + 3600  # set properly after the warm-up
    barrier.wait()
    start = time.perf_counter()
    stop_at[0] = start + max_seconds
    for t in threads:
        t.join()
    out.put((latencies, time.perf_counter() - start, errors))


def measure_http(url: str, path: str, bodies: list[dict[str, Any]], n: int, concurrency: int,
                 max_seconds: float) -> dict[str, Any]:
    """The load from a separate process; latency percentiles (ms), decisions/s, errors."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    payloads = [json.dumps(b).encode() for b in bodies]
    proc = ctx.Process(target=_load,
                       args=(url, path, payloads, n, concurrency, max_seconds, queue))
    proc.start()
    latencies, wall, errors = queue.get(timeout=max_seconds + 600)
    proc.join()
    lat = np.asarray(latencies) * 1e3
    return {**percentiles(lat), "rate": len(lat) / wall, "errors": errors,
            "n": len(lat) + len(errors)}


def percentiles(lat_ms: Any) -> dict[str, float]:
    lat = np.asarray(lat_ms, dtype=float)
    if lat.size == 0:
        return {"p50": float("nan"), "p95": float("nan"), "p99": float("nan")}
    return {f"p{q}": float(np.percentile(lat, q)) for q in (50, 95, 99)}


def measure_inprocess(call: Callable[[int], object], n: int, max_seconds: float
                      ) -> dict[str, Any]:
    """Time ``call(i)`` for i = 0 .. n-1 in this process (stopping after ``max_seconds``)."""
    call(0)
    lat = []
    stop = time.perf_counter() + max_seconds
    for i in range(n):
        t0 = time.perf_counter()
        call(i)
        lat.append(time.perf_counter() - t0)
        if time.perf_counter() > stop:
            break
    arr = np.asarray(lat) * 1e3
    return {**percentiles(arr), "rate": len(arr) / (arr.sum() / 1e3), "n": len(arr),
            "errors": []}


LIGHT = ("predict (1 fill + 1 soil item)", "optimise-scoop")


def light_rows(bundle: Any, url: str, n: int, max_seconds: float
               ) -> list[tuple[str, str, int, dict[str, Any]]]:
    """The light endpoints at concurrency 1, in process and over HTTP (their HTTP overhead)."""
    body = decision_bodies(bundle, 1)[0]
    s = np.asarray(body["soil_state"])[None]
    arm = ({"depth": body["penetration_depth"], "dragged": body["dragged_length"]}
           if "penetration_depth" in body else {})
    arm_fields: dict[str, Any] = {k: body[k] for k in ("penetration_depth", "dragged_length")
                                  if k in body}
    u = np.asarray(bundle.action_bounds, dtype=float).mean(axis=1)
    d = float(bundle.drag_step)
    predict: dict[str, Any] = {
        "fill": [{"soil_state": body["soil_state"], "action": u.tolist(), **arm_fields}],
        "soil": [{"soil_state": body["soil_state"], "drag_length": d}]}
    scoop: dict[str, Any] = {"soil_state": body["soil_state"], "target_fill": TARGET_FILL,
                             **arm_fields}

    def predict_call(i: int) -> object:
        return bundle.predict_fill(s, u[None], **arm), bundle.predict_soil(s, np.array([d]))

    def scoop_call(i: int) -> object:
        return bundle.optimise_scoop(s, TARGET_FILL, **arm)

    calls: dict[str, tuple[str, dict[str, Any], Callable[[int], object]]] = {
        LIGHT[0]: ("/v1/predict", predict, predict_call),
        LIGHT[1]: ("/v1/optimise-scoop", scoop, scoop_call),
    }
    rows = []
    for name, (path, req, call) in calls.items():
        rows.append((name, "in process", 1, measure_inprocess(call, n, max_seconds)))
        rows.append((name, "HTTP", 1, measure_http(url, path, [req], n, 1, max_seconds)))
    return rows


def load_average() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


# --------------------------------------------------------------------------- main
def _errors_text(errors: list[str]) -> str:
    if not errors:
        return "0"
    counts: dict[str, int] = {}
    for e in errors:
        counts[e] = counts.get(e, 0) + 1
    return f"{len(errors)} (" + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + ")"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model-dir", type=Path, default=None)
    parser.add_argument("--fresh", action="store_true", help="rebuild the cached bundle set")
    # 800: the p99 is then the 8th-largest answer (of 120, the default until 2026-12-22, it
    # was the second-largest: one slow answer moved it by milliseconds)
    parser.add_argument("--requests", type=int, default=800,
                        help="decisions (200 answers) per row at most")
    parser.add_argument("--max-seconds", type=float, default=30.0,
                        help="seconds per row at most (the row then has fewer requests)")
    parser.add_argument("--paths", default=None,
                        help="decision paths "
                             "SAMPLER:HESSIAN[:WARM_START[:STARTS[:ENGINE[:RULE]]]], "
                             "comma-separated (default: the reference "
                             "importance:fd:option:training, the defaults and each other "
                             "sampler, warm start and starts one at a time); the first is the "
                             "reference of the ratios")
    parser.add_argument("--solo-threads", type=int, default=1,
                        help="the server's BUCKETFILL_SOLO_TORCH_THREADS: torch threads of a "
                             "request whose model work runs alone (1, the service default: "
                             "one thread, as a concurrent request; 0: the CPUs per worker)")
    parser.add_argument("--states", choices=("recorded", "loop", "training"),
                        default="recorded",
                        help="the requests' states: 'recorded', the first decision of "
                             "closed-loop episodes (nothing dragged, the full stroke ahead, "
                             "targets 0.40 / 0.65 / 0.95: what the dig loop sends); 'loop', "
                             "every decision of two episodes per target (the stroke left as "
                             "sent); 'training', "
                             "rows of the fill model's training data with their arm state "
                             "(dragged up to the stroke) and the full stroke ahead, target 0.65 "
                             "(the earlier benchmark's states)")
    parser.add_argument("--env", action="append", default=[],
                        help="extra server setting NAME=VALUE (BUCKETFILL_NAME), repeatable, "
                             "e.g. --env workers=2 --env model_concurrency=1")
    args = parser.parse_args(argv)
    extra_env = server_env(args.env)
    if args.solo_threads < 0:
        parser.error(f"--solo-threads must be >= 0, got {args.solo_threads}")

    import torch

    torch.set_num_threads(1)
    model_dir = args.model_dir or default_bundle_root(args.fresh)
    paths = ([DecisionPath(tuple(zip(FIELDS, p.split(":"), strict=False)))
              for p in args.paths.split(",")] if args.paths else decision_paths())
    ref_path = paths[0]
    from bucketfill.service.settings import ServiceSettings

    solo = ServiceSettings(model_dir=model_dir, torch_threads=1,
                           solo_torch_threads=args.solo_threads).solo_threads()
    print(f"cores={os.cpu_count()}, torch threads 1 in process; in the server 1 per request "
          f"beside other model work, {solo} for a request whose model work runs alone "
          f"(BUCKETFILL_SOLO_TORCH_THREADS={args.solo_threads})"
          + "".join(f", {k}={v}" for k, v in extra_env.items()) + f"; load average "
          f"{load_average()}")

    rows: list[tuple[str, str, int, dict[str, Any]]] = []
    decisions: dict[str, list[str]] = {}
    states = load_first_bundle(model_dir)
    bodies = (recorded_bodies(states, every=args.states == "loop")
              if args.states in ("recorded", "loop") else decision_bodies(states))
    strokes = sorted({round(b["remaining_stroke"], 3) for b in bodies})
    print(f"{len(bodies)} request states ({args.states}), remaining stroke {strokes} m, targets "
          f"{sorted({b['target_fill'] for b in bodies})}")
    for path in paths:
        bundle = load_first_bundle(model_dir, path.control())
        if path == ref_path:
            print(f"model {bundle.name}/{bundle.version}: fill n={len(bundle.fill_model.train_X)}"
                  f", soil n={[len(m.train_X) for m in bundle.soil_models]}, "
                  f"fill inputs {bundle.manifest.get('fill_inputs', 'seed')}; full stroke "
                  f"{FULL_STROKE_M} m = {round(FULL_STROKE_M / bundle.drag_step)} drag "
                  f"options, default samples {bundle.settings.samples}")
        decisions[path.label] = [decide_in_process(bundle, b).decision for b in bodies]

        def call(i: int, bundle: Any = bundle, bodies: list[dict[str, Any]] = bodies) -> object:
            return decide_in_process(bundle, bodies[i % len(bodies)])

        rows.append((path.label, "in process", 1,
                     measure_inprocess(call, args.requests, args.max_seconds)))
        proc, url = start_server(model_dir, {**path.env(), "BUCKETFILL_TORCH_THREADS": "1",
                                             "BUCKETFILL_SOLO_TORCH_THREADS":
                                             str(args.solo_threads), **extra_env})
        try:
            # one untimed pass over the states first, as in process: the fresh server's first
            # request at each target solves that target's start table (amortised starts); its
            # one-time cost is printed, the timed rows are the steady state
            first = []
            for b in bodies:
                t0 = time.perf_counter()
                request(url, "POST", "/v1/decide-transition", json.dumps(b).encode())
                first.append(1e3 * (time.perf_counter() - t0))
            print(f"  {path.label}: first pass over the {len(bodies)} states on the fresh "
                  f"server, ms: max {max(first):.0f}, median {np.median(first):.0f}", flush=True)
            for c in CONCURRENCY:
                http_row = measure_http(url, "/v1/decide-transition", bodies, args.requests, c,
                                        args.max_seconds)
                rows.append((path.label, "HTTP", c, http_row))
            if path == paths[-1]:
                _, data, _ = request(url, "GET", "/openapi.json")
                doc = json.loads(data)
                example = (doc["paths"]["/v1/decide-transition"]["post"]["requestBody"]
                           ["content"]["application/json"].get("example"))
                if example is not None:
                    rows.append((f"{path.label}, OpenAPI example", "HTTP", 1, measure_http(
                        url, "/v1/decide-transition", [example], args.requests, 1,
                        args.max_seconds)))
                rows += light_rows(bundle, url, args.requests, args.max_seconds)
        finally:
            stop_server(proc)
        print(f"  {path.label}: measured; load average {load_average()}", flush=True)

    ref = {(where, c): r for label, where, c, r in rows if label == ref_path.label}
    what = ("decide-transition as the dig loop sends it (the stroke left" if args.states == "loop"
            else f"full-stroke decide-transition ({FULL_STROKE_M} m")
    print(f"\n{what}, default samples), {len(bodies)} soil "
          f"states; path = sampler, Hessian; ratio = {ref_path.label}'s p50 / this p50 in the "
          "same place and concurrency")
    print(f"{'path':<36} {'where':<10} {'conc':>4} {'n':>4} {'p50 ms':>8} {'p95 ms':>8} "
          f"{'p99 ms':>8} {'dec/s':>7} {'ratio':>6}  errors")
    labels = {p.label for p in paths}
    for label, where, c, r in rows:
        base = ref.get((where, c)) if label in labels else None
        ratio = f"{base['p50'] / r['p50']:6.2f}" if base else "     -"
        print(f"{label:<36} {where:<10} {c:>4} {r['n']:>4} {r['p50']:>8.1f} {r['p95']:>8.1f} "
              f"{r['p99']:>8.1f} {r['rate']:>7.1f} {ratio}  {_errors_text(r['errors'])}")
    by_row = {(label, where): r for label, where, c, r in rows if c == 1}
    for name in LIGHT:
        over = by_row[(name, "HTTP")]["p50"] - by_row[(name, "in process")]["p50"]
        print(f"HTTP overhead at the median, {name}: {over:.1f} ms")
    print(f"\nsame decision as {ref_path.label} on the {len(bodies)} soil states:")
    for path in paths:
        same = sum(a == b for a, b in zip(decisions[path.label], decisions[ref_path.label],
                                          strict=True))
        print(f"  {path.label:<24} {same}/{len(bodies)}")

    def goal(label: str, value: float, target: float, lower_is_better: bool = True) -> None:
        met = value <= target if lower_is_better else value >= target
        sign = "<=" if lower_is_better else ">="
        print(f"  {label:<56} {value:8.1f}  goal {sign} {target:g}  {'met' if met else 'MISSED'}")

    # the goals are on full-stroke decisions; the loop's requests (most with less of
    # the stroke left) are measured beside them, not held to them
    print("\ngoals (over HTTP):" if args.states != "loop" else
          "\nthe issue's goals are on full-stroke decisions (--states recorded): not judged here")
    for path in paths if args.states != "loop" else []:
        by = {(where, c): r for label, where, c, r in rows if label == path.label}
        goal(f"{path.label}: p99 ms at concurrency 1", by[("HTTP", 1)]["p99"], GOAL_C1_P99_MS)
        c8 = by[("HTTP", 8)]
        goal(f"{path.label}: decisions/s at concurrency 8", c8["rate"], GOAL_C8_RATE, False)
        goal(f"{path.label}: p99 ms at concurrency 8", c8["p99"], GOAL_C8_P99_MS)
        goal(f"{path.label}: errors at concurrency 8", len(c8["errors"]), 0)
    print(f"load average at the end {load_average()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
