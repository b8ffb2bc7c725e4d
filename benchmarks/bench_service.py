"""Benchmark of the model service over real HTTP.

``bucketfill serve`` runs under uvicorn on loopback (a subprocess); a separate load process
sends requests at concurrency 1 and 8 (threads with keep-alive httpx clients) and reports p50 /
p99 latency and throughput of predict, optimise-scoop and decide-transition. The same calls are
timed in-process on the same bundle set, so the HTTP overhead (median over HTTP at concurrency 1
minus median in-process) is measured in the same run.

Goals (2 cores): predict p99 ≤ 10 ms at concurrency 1; decide-transition p99 ≤ 100 ms;
HTTP overhead ≤ 2 ms at the median.

    python benchmarks/bench_service.py [--model-dir DIR] [--requests N]

Without ``--model-dir`` a small bundle set is trained first on simulator trials (as the tests do).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

GOAL_PREDICT_P99_MS = 10.0
GOAL_DECIDE_P99_MS = 100.0
GOAL_OVERHEAD_MS = 2.0
CONCURRENCY = (1, 8)


# --------------------------------------------------------------------------- set-up
def build_bundle_root(base: Path, n_trials: int = 60, seed: int = 0) -> Path:
    """Collect simulator trials and train a small bundle set under ``base``; return its root."""
    from bucketfill.models.training import TrainConfig, train_bundle_set
    from bucketfill.sim.collector import collect

    data = base / "trials"
    collect(data, trials=n_trials, seed=seed, progress=False)
    root = base / "bundles"
    train_bundle_set(
        data, root, name="bench", version="v1", config=TrainConfig(fill_points=150, soil_points=300)
    )
    return root


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start_server(model_dir: Path) -> tuple[subprocess.Popen[bytes], str]:
    """Start ``bucketfill serve`` on a free loopback port and wait until it is ready."""
    import httpx

    port = _free_port()
    env = {**os.environ, "BUCKETFILL_TORCH_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "bucketfill.cli", "serve", "--model-dir", str(model_dir),
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        env=env,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"bucketfill serve exited with {proc.returncode}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("bucketfill serve did not become ready")


# --------------------------------------------------------------------------- load process
def _load(url: str, path: str, body: dict[str, Any], n: int, concurrency: int, out: Any) -> None:
    """Send ``n`` requests from ``concurrency`` threads; put (latencies s, wall s, errors)."""
    import httpx

    per_thread = [n // concurrency + (1 if i < n % concurrency else 0) for i in range(concurrency)]
    latencies: list[float] = []
    errors = [0]
    lock = threading.Lock()
    payload = json.dumps(body).encode()
    headers = {"content-type": "application/json"}

    def worker(count: int) -> None:
        with httpx.Client(base_url=url, timeout=30) as client:
            for _ in range(3):  # warm the connection
                client.post(path, content=payload, headers=headers)
            barrier.wait()
            mine = []
            for _ in range(count):
                t0 = time.perf_counter()
                r = client.post(path, content=payload, headers=headers)
                mine.append(time.perf_counter() - t0)
                if r.status_code != 200:
                    with lock:
                        errors[0] += 1
            with lock:
                latencies.extend(mine)

    barrier = threading.Barrier(concurrency + 1)
    threads = [threading.Thread(target=worker, args=(c,)) for c in per_thread]
    for t in threads:
        t.start()
    barrier.wait()
    start = time.perf_counter()
    for t in threads:
        t.join()
    out.put((latencies, time.perf_counter() - start, errors[0]))


def measure_http(url: str, path: str, body: dict[str, Any], n: int, concurrency: int) -> dict:
    """Run the load in a separate process; return p50, p99 (ms), throughput (1/s), errors."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_load, args=(url, path, body, n, concurrency, queue))
    proc.start()
    latencies, wall, errors = queue.get(timeout=600)
    proc.join()
    lat = np.asarray(latencies) * 1e3
    return {
        "p50": float(np.percentile(lat, 50)),
        "p99": float(np.percentile(lat, 99)),
        "throughput": len(lat) / wall,
        "errors": errors,
        "n": len(lat),
    }


def measure_inprocess(call: Callable[[], object], n: int) -> dict:
    """Time ``call`` ``n`` times in this process; p50 and p99 in ms."""
    for _ in range(3):
        call()
    lat = []
    for _ in range(n):
        t0 = time.perf_counter()
        call()
        lat.append(time.perf_counter() - t0)
    arr = np.asarray(lat) * 1e3
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99))}


# --------------------------------------------------------------------------- main
def _requests(bundle: Any) -> dict[str, tuple[str, dict[str, Any], Callable[[], object], int]]:
    X = np.asarray(bundle.fill_model.train_X, dtype=float)
    n_s = len(bundle.soil_names)
    s = X[len(X) // 2, :n_s]
    u = np.clip(X[len(X) // 2, n_s:], bundle.action_bounds[:, 0], bundle.action_bounds[:, 1])
    d = float(bundle.drag_step)
    stroke = 8 * d
    S, U, V = s[None], u[None], np.array([d])

    def predict_call() -> object:
        return bundle.predict_fill(S, U), bundle.predict_soil(S, V)

    return {
        "predict": (
            "/v1/predict",
            {"fill": [{"soil_state": s.tolist(), "action": u.tolist()}],
             "soil": [{"soil_state": s.tolist(), "drag_length": d}]},
            predict_call,
            1,
        ),
        "optimise-scoop": (
            "/v1/optimise-scoop",
            {"soil_state": s.tolist(), "target_fill": 0.65},
            lambda: bundle.optimise_scoop(S, 0.65),
            1,
        ),
        "decide-transition": (
            "/v1/decide-transition",
            {"soil_state": s.tolist(), "target_fill": 0.65, "remaining_stroke": stroke,
             "samples": 64},
            lambda: bundle.decide_transition(s, 0.65, stroke, k=64),
            8,
        ),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model-dir", type=Path, default=None)
    parser.add_argument("--requests", type=int, default=400, help="requests per predict run")
    args = parser.parse_args(argv)

    import torch

    from bucketfill.models.bundleset import ControllerBundle, find_bundle_sets

    torch.set_num_threads(1)
    tmp = None
    model_dir = args.model_dir
    if model_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-service-")
        t0 = time.perf_counter()
        model_dir = build_bundle_root(Path(tmp.name))
        print(f"trained a bundle set on simulator trials in {time.perf_counter() - t0:.1f} s")
    sets = find_bundle_sets(model_dir)
    if not sets:
        print(f"no bundle sets under {model_dir}", file=sys.stderr)
        return 2
    first = sorted(sets)[0]
    bundle = ControllerBundle.load(sets[first][-1])
    print(f"model {bundle.name}/{bundle.version}: n_s={len(bundle.soil_names)}, "
          f"fill points={len(bundle.fill_model.train_X)}; cores={os.cpu_count()}, torch threads=1")
    proc, url = start_server(model_dir)
    rows = []
    try:
        for name, (path, body, call, scale) in _requests(bundle).items():
            n = max(20, args.requests // scale // (10 if name != "predict" else 1))
            ref = measure_inprocess(call, n)
            for c in CONCURRENCY:
                http = measure_http(url, path, body, max(n, 2 * c), c)
                rows.append((name, c, http, ref))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        if tmp is not None:
            tmp.cleanup()

    print(f"\n{'endpoint':<18} {'conc':>4} {'n':>5} {'p50 ms':>8} {'p99 ms':>8} {'req/s':>8} "
          f"{'in-proc p50':>11} {'overhead':>9} {'errors':>6}")
    results: dict[tuple[str, int], dict] = {}
    for name, c, http, ref in rows:
        over = http["p50"] - ref["p50"]
        results[(name, c)] = {**http, "ref": ref, "overhead": over}
        print(f"{name:<18} {c:>4} {http['n']:>5} {http['p50']:>8.2f} {http['p99']:>8.2f} "
              f"{http['throughput']:>8.1f} {ref['p50']:>11.2f} {over:>9.2f} {http['errors']:>6}")

    def goal(label: str, value: float, target: float) -> None:
        verdict = "met" if value <= target else "MISSED"
        print(f"  {label:<48} {value:8.2f} ms  goal ≤ {target:g} ms  "
              f"ratio {value / target:5.2f}  {verdict}")

    print("\ngoals:")
    goal("predict p99 at concurrency 1", results[("predict", 1)]["p99"], GOAL_PREDICT_P99_MS)
    goal("decide-transition p99 at concurrency 1", results[("decide-transition", 1)]["p99"],
         GOAL_DECIDE_P99_MS)
    goal("decide-transition p99 at concurrency 8", results[("decide-transition", 8)]["p99"],
         GOAL_DECIDE_P99_MS)
    for name in ("predict", "optimise-scoop", "decide-transition"):
        goal(f"HTTP overhead at the median, {name}", results[(name, 1)]["overhead"],
             GOAL_OVERHEAD_MS)
    return 0


if __name__ == "__main__":
    sys.exit(main())
