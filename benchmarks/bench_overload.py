"""Benchmark of the service under overload, and probes of its HTTP edge, against real uvicorn.

``bucketfill serve`` (its default settings; the bundle set of ``bench_service``: ``bucketfill
train`` at its defaults on 400 simulator trials) on a free loopback port.

**Overload.** ``--clients`` (32) clients, each on its own keep-alive connection in a separate
load process, send full-stroke decisions (``/v1/decide-transition``, remaining stroke 0.36 m,
default samples) back to back for ``--seconds`` (30). A client that gets 503 with
``Retry-After`` waits that long before its next request, as the contract asks (``--no-backoff``:
it does not, the harsher load). Throughout, the server's resident memory is sampled every 0.1
s and a prober sends a light request every 0.5 s (``/healthz``; a one-item ``/v1/predict``,
which has its model's light admission lane, beside the heavy lane the decisions fill, so it is
neither queued behind them nor refused because of them); the report counts the predicts
answered 200 and refused (503 ``overloaded``) during the load. From the moment the load stops
(the clients send nothing more; their last requests may still run), the prober sends
``/healthz`` and a predict every 0.05 s and records when each first gets 200.
``--largest``: the clients send the largest decision the request limits allow instead
(``max_drag_options`` options of ``max_samples`` samples), the bound on memory per request.

Goals (issue 12): every answer within 1 s, a result or 503 ``overloaded`` with Retry-After;
RSS <= 1.5 GB throughout; after the load stops, light requests answered normally (200) within
1 s; during the load, ``/healthz`` and every predict answered 200 within 1 s.

**Probes** (``--probes``, also run by default): each on its own connection(s), the server's
edge limits at their defaults (``max_header_bytes`` 32768, ``header_timeout_s`` 10,
``body_timeout_s`` 10, ``max_connections`` 512), RSS sampled throughout:

- a complete 20 MB header on ``/healthz``: 431 ``header_too_large`` at once;
- eight unterminated 50 MB heads sent at once: 431 or cut off, RSS unchanged;
- a head sent one header line per second, never finished: 408 at the head deadline;
- a connection that sends nothing: 408 at the head deadline;
- a body sent at one byte per 2 s: 408 at the body deadline;
- 2000 stalled uploads (head and 10 of 1000 body bytes, then nothing): the connections over
  the cap get 503 ``overloaded`` at once, the others 408 at the body deadline; all closed.

Every refusal must come within its deadline plus ``PROBE_MARGIN_S``; RSS must not grow by more
than ``RSS_GROWTH_MB``; ``/healthz`` must answer 200 after them.

    python benchmarks/bench_overload.py [--model-dir DIR] [--clients N] [--seconds S]
                                        [--no-backoff] [--skip-overload] [--skip-probes]
"""

from __future__ import annotations

import argparse
import http.client
import json
import multiprocessing as mp
import os
import selectors
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_service as bs  # the shared set-up of the service benchmarks

GOAL_ANSWER_S = 1.0
GOAL_RSS_MB = 1536.0
GOAL_LIGHT_AFTER_S = 1.0
PROBE_MARGIN_S = 2.0
RSS_GROWTH_MB = 64.0
RECOVERY_GIVE_UP_S = 60.0
# the defaults of the settings the probes test (service/settings.py)
HEADER_TIMEOUT_S = 10.0
BODY_TIMEOUT_S = 10.0
MAX_CONNECTIONS = 512


class RssSampler:
    """Samples the server's resident memory every ``interval_s`` in a thread."""

    def __init__(self, pid: int, interval_s: float = 0.1) -> None:
        self.pid = pid
        self.interval_s = interval_s
        self.samples: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append((time.monotonic(), bs.rss_mb(self.pid)))
            self._stop.wait(self.interval_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def peak(self, since: float = 0.0) -> float:
        return max((m for t, m in self.samples if t >= since), default=float("nan"))

    def now(self) -> float:
        return bs.rss_mb(self.pid)


# --------------------------------------------------------------------------- overload
def _clients(url: str, bodies: list[bytes], clients: int, seconds: float, backoff: bool,
             out: Any, stopped: Any) -> None:
    """The load process: ``clients`` threads send heavy requests for ``seconds``; put the
    records (start offset s, latency s, status, code, Retry-After)."""
    host, port = url.removeprefix("http://").split(":")
    records: list[tuple[float, float, int, str, str | None]] = []
    lock = threading.Lock()
    begin = time.monotonic()
    end = begin + seconds

    def client(i: int) -> None:
        conn = http.client.HTTPConnection(host, int(port), timeout=120)
        j = i
        while time.monotonic() < end:
            t0 = time.monotonic()
            try:
                status, data, headers = bs.request(url, "POST", "/v1/decide-transition",
                                                   bodies[j % len(bodies)], conn=conn)
                code = "ok" if status == 200 else bs.error_code(status, data)
                retry = headers.get("retry-after")
            except OSError as exc:
                status, code, retry = 0, type(exc).__name__, None
                conn.close()
                conn = http.client.HTTPConnection(host, int(port), timeout=120)
            dt = time.monotonic() - t0
            with lock:
                records.append((t0 - begin, dt, status, code, retry))
            j += clients
            if backoff and status == 503 and retry is not None:
                time.sleep(min(float(retry), max(end - time.monotonic(), 0.0)))
        conn.close()

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    time.sleep(max(end - time.monotonic(), 0.0))
    stopped.set()  # the clients send nothing more; their last requests may still run
    for t in threads:
        t.join()
    out.put(records)


def _light(url: str, bodies: dict[str, tuple[str, str, bytes | None]]
           ) -> dict[str, tuple[int, str, float]]:
    """Each light request once, on a new connection: (status, code, seconds)."""
    got = {}
    for name, (method, path, body) in bodies.items():
        t0 = time.monotonic()
        try:
            status, data, _ = bs.request(url, method, path, body, timeout=60)
            code = "ok" if status == 200 else bs.error_code(status, data)
        except OSError as exc:
            status, code = 0, type(exc).__name__
        got[name] = (status, code, time.monotonic() - t0)
    return got


def largest_bodies(bundle: Any) -> list[dict[str, Any]]:
    """Decisions of the largest size the default request limits allow."""
    from bucketfill.service.settings import ServiceSettings

    fields = ServiceSettings.model_fields
    options = int(fields["max_drag_options"].default)
    samples = int(fields["max_samples"].default)
    bodies = bs.decision_bodies(bundle, stroke=(options + 0.5) * bundle.drag_step)
    return [{**b, "samples": samples} for b in bodies]


def run_overload(url: str, pid: int, bundle: Any, clients: int, seconds: float,
                 backoff: bool, largest: bool = False) -> bool:
    bodies = largest_bodies(bundle) if largest else bs.decision_bodies(bundle)
    heavy = [json.dumps(b).encode() for b in bodies]
    predict = bs.decision_bodies(bundle, 1)[0]
    item = {k: v for k, v in predict.items() if k in ("soil_state", "penetration_depth",
                                                      "dragged_length")}
    item["action"] = [float(v) for v in np.asarray(bundle.action_bounds).mean(axis=1)]
    light = {"healthz": ("GET", "/healthz", None),
             "predict": ("POST", "/v1/predict", json.dumps({"fill": [item]}).encode())}
    ctx = mp.get_context("spawn")
    out, stopped = ctx.Queue(), ctx.Event()
    during: list[tuple[float, dict[str, tuple[int, str, float]]]] = []
    with RssSampler(pid) as rss:
        before = rss.now()
        load = ctx.Process(target=_clients, args=(url, heavy, clients, seconds, backoff, out,
                                                  stopped))
        start = time.monotonic()
        load.start()
        while not stopped.wait(0.5):
            during.append((time.monotonic() - start, _light(url, light)))
        stop_t = time.monotonic()
        recovered: dict[str, tuple[int, str, float]] = {}
        last: dict[str, tuple[int, str, float]] = {}
        while len(recovered) < len(light) and time.monotonic() - stop_t < RECOVERY_GIVE_UP_S:
            for name, res in _light(url, {k: v for k, v in light.items()
                                          if k not in recovered}).items():
                last[name] = res
                if res[0] == 200:
                    recovered[name] = (res[0], res[1], time.monotonic() - stop_t)
            time.sleep(0.05)
        records = out.get(timeout=600)
        load.join()
        drained = time.monotonic() - stop_t
        time.sleep(1.0)
        peak = rss.peak()
        settled = rss.now()
    lat = np.asarray([r[1] for r in records])
    codes: dict[str, int] = {}
    for r in records:
        codes[r[3]] = codes.get(r[3], 0) + 1
    ok = [r for r in records if r[3] == "ok"]
    refused = [r for r in records if r[3] == "overloaded"]
    no_retry_after = sum(1 for r in refused if r[4] is None)
    late = [r for r in records if r[1] > GOAL_ANSWER_S]
    kind = (f"largest decisions ({len(bodies) and bodies[0]['samples']} samples)" if largest
            else "full-stroke decisions")
    print(f"\noverload: {clients} clients x {seconds:g} s of {kind} "
          f"({'honouring Retry-After' if backoff else 'no back-off'}); load average "
          f"{bs.load_average()}")
    print(f"  answers {len(records)}: " + ", ".join(f"{k} {v}" for k, v in sorted(codes.items()))
          + f"; decisions/s {len(ok) / seconds:.1f}")
    for label, rs in (("all", records), ("200", ok), ("503 overloaded", refused)):
        p = bs.percentiles([r[1] * 1e3 for r in rs])
        mx = max((r[1] for r in rs), default=float("nan")) * 1e3
        print(f"  latency {label:<15} n={len(rs):>5}  p50 {p['p50']:7.1f}  p99 {p['p99']:7.1f}"
              f"  max {mx:7.1f} ms")
    print(f"  answers over {GOAL_ANSWER_S:g} s: {len(late)}"
          + (f" (first at {late[0][0]:.1f} s: {late[0][3]} after {late[0][1]:.2f} s)"
             if late else ""))
    print(f"  503 overloaded without Retry-After: {no_retry_after}")
    print(f"  RSS before {before:.0f} MB, peak {peak:.0f} MB, after {settled:.0f} MB")
    worst: dict[str, tuple[int, str, float]] = {}
    for _, probe in during:
        for name, res in probe.items():
            if name not in worst or res[2] > worst[name][2]:
                worst[name] = res
    for name, (status, code, dt) in worst.items():
        n_ok = sum(1 for _, p in during if p[name][0] == 200)
        n_refused = sum(1 for _, p in during if p[name][1] == "overloaded")
        other = len(during) - n_ok - n_refused
        print(f"  light {name} during the load: {n_ok} of {len(during)} answered 200, "
              f"{n_refused} refused 503 overloaded"
              + (f", {other} other" if other else "")
              + f"; slowest {dt * 1e3:.1f} ms ({status} {code})")
    for name in light:
        if name in recovered:
            print(f"  light {name} after the load: first 200 {recovered[name][2]:.2f} s after "
                  "it stopped (asked every 0.05 s)")
        else:
            print(f"  light {name} after the load: no 200 within {RECOVERY_GIVE_UP_S:g} s (last "
                  f"{last[name][0]} {last[name][1]})")
    print(f"  the clients' last requests finished {drained:.2f} s after the load stopped")
    checks = [
        ("every answer within 1 s", len(late) == 0 and lat.size > 0),
        ("every answer a result or 503 overloaded with Retry-After",
         set(codes) <= {"ok", "overloaded"} and no_retry_after == 0),
        ("RSS <= 1.5 GB throughout", peak <= GOAL_RSS_MB),
        ("light requests 200 within 1 s after the load",
         len(recovered) == len(light)
         and all(dt <= GOAL_LIGHT_AFTER_S for _, _, dt in recovered.values())),
        ("healthz 200 within 1 s during the load",
         all(p["healthz"][0] == 200 and p["healthz"][2] <= GOAL_ANSWER_S for _, p in during)),
        ("predict 200 within 1 s during the load (light lane)",
         len(during) > 0
         and all(p["predict"][0] == 200 and p["predict"][2] <= GOAL_ANSWER_S for _, p in during)),
    ]
    for label, met in checks:
        print(f"  goal: {label:<58} {'met' if met else 'MISSED'}")
    return all(m for _, m in checks)


# --------------------------------------------------------------------------- probes
def _read_answer(sock: socket.socket, timeout: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes (or ``timeout``); (bytes, seconds)."""
    t0 = time.monotonic()
    sock.settimeout(timeout)
    out = b""
    try:
        while chunk := sock.recv(65536):
            out += chunk
    except OSError:
        pass
    return out, time.monotonic() - t0


def _status(answer: bytes) -> str:
    if not answer:
        return "closed"
    head = answer.split(b"\r\n", 1)[0].split(b" ")
    code = ""
    try:
        code = json.loads(answer.partition(b"\r\n\r\n")[2])["error"]["code"]
    except (ValueError, KeyError, TypeError):
        pass
    return f"{head[1].decode()} {code}".strip() if len(head) > 1 else "?"


def _connect(host: str, port: int) -> socket.socket:
    return socket.create_connection((host, port), timeout=30)


def _probe_complete_huge_header(host: str, port: int) -> tuple[str, float]:
    with _connect(host, port) as sock:
        t0 = time.monotonic()
        try:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: p\r\nX-Big: " + b"a" * 20_000_000
                         + b"\r\n\r\n")
        except OSError:
            pass
        answer, _ = _read_answer(sock, 30)
        return _status(answer), time.monotonic() - t0


def _probe_unterminated_heads(host: str, port: int) -> tuple[str, float]:
    results: list[str] = []
    t0 = time.monotonic()

    def one() -> None:
        with _connect(host, port) as sock:
            try:
                sock.sendall(b"GET /healthz HTTP/1.1\r\nX-Big: " + b"a" * 50_000_000)
            except OSError:
                pass
            results.append(_status(_read_answer(sock, 30)[0]))

    threads = [threading.Thread(target=one) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return "/".join(sorted(set(results))), time.monotonic() - t0


def _probe_slow_head(host: str, port: int) -> tuple[str, float]:
    with _connect(host, port) as sock:
        t0 = time.monotonic()
        sock.sendall(b"GET /healthz HTTP/1.1\r\n")
        sock.settimeout(1.0)
        answer = b""
        while time.monotonic() - t0 < HEADER_TIMEOUT_S + 5 * PROBE_MARGIN_S:
            try:
                sock.sendall(b"X-Slow: 1\r\n")
                chunk = sock.recv(65536)
                if not chunk:
                    break
                answer += chunk
            except TimeoutError:
                continue
            except OSError:
                break
        return _status(answer), time.monotonic() - t0


def _probe_silent(host: str, port: int) -> tuple[str, float]:
    with _connect(host, port) as sock:
        answer, dt = _read_answer(sock, HEADER_TIMEOUT_S + 5 * PROBE_MARGIN_S)
        return _status(answer), dt


def _probe_slow_body(host: str, port: int) -> tuple[str, float]:
    with _connect(host, port) as sock:
        t0 = time.monotonic()
        sock.sendall(b"POST /v1/predict HTTP/1.1\r\nHost: p\r\nContent-Type: application/json"
                     b"\r\nContent-Length: 1000\r\n\r\n{")
        sock.settimeout(2.0)
        answer = b""
        while time.monotonic() - t0 < BODY_TIMEOUT_S + 5 * PROBE_MARGIN_S:
            try:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                answer += chunk
            except TimeoutError:
                try:
                    sock.sendall(b" ")  # one byte per 2 s
                except OSError:
                    break
            except OSError:
                break
        return _status(answer), time.monotonic() - t0


def _probe_stalled_uploads(host: str, port: int, n: int = 2000) -> tuple[str, float]:
    """``n`` connections each send a head and 10 body bytes, then nothing."""
    socks = []
    t0 = time.monotonic()
    head = (b"POST /v1/predict HTTP/1.1\r\nHost: p\r\nContent-Type: application/json\r\n"
            b"Content-Length: 1000\r\n\r\n{\"fill\": [")
    for _ in range(n):
        s = _connect(host, port)
        s.sendall(head)
        socks.append(s)
    statuses: dict[str, int] = {}
    slowest = {"408": 0.0, "503": 0.0}
    sel = selectors.DefaultSelector()
    buffers: dict[socket.socket, bytes] = {}
    for s in socks:
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, data=s)
        buffers[s] = b""
    open_ = set(socks)
    give_up = t0 + BODY_TIMEOUT_S + 5 * PROBE_MARGIN_S
    while open_ and time.monotonic() < give_up:
        for key, _ in sel.select(timeout=0.5):
            s = key.data
            try:
                chunk = s.recv(65536)
            except OSError:
                chunk = b""
            if chunk:
                buffers[s] += chunk
                continue
            sel.unregister(s)
            open_.discard(s)
            st = _status(buffers[s])
            statuses[st] = statuses.get(st, 0) + 1
            code = st.split(" ")[0]
            if code in slowest:
                slowest[code] = max(slowest[code], time.monotonic() - t0)
    statuses["still open"] = len(open_)
    for s in socks:
        s.close()
    text = ", ".join(f"{k} x{v}" for k, v in sorted(statuses.items()) if v)
    return (f"{text}; last 503 at {slowest['503']:.1f} s, last 408 at {slowest['408']:.1f} s",
            time.monotonic() - t0)


def run_probes(url: str, pid: int) -> bool:
    host, port_text = url.removeprefix("http://").split(":")
    port = int(port_text)
    probes: list[tuple[str, Callable[[str, int], tuple[str, float]], str, float]] = [
        ("complete 20 MB header on /healthz", _probe_complete_huge_header,
         "431 header_too_large", PROBE_MARGIN_S),
        ("8 unterminated 50 MB heads at once", _probe_unterminated_heads,
         "431 header_too_large", PROBE_MARGIN_S),
        ("head, one line per second", _probe_slow_head, "408 request_timeout",
         HEADER_TIMEOUT_S + PROBE_MARGIN_S),
        ("connection sending nothing", _probe_silent, "408 request_timeout",
         HEADER_TIMEOUT_S + PROBE_MARGIN_S),
        ("body at one byte per 2 s", _probe_slow_body, "408 request_timeout",
         BODY_TIMEOUT_S + PROBE_MARGIN_S),
        ("2000 stalled uploads", _probe_stalled_uploads, "", BODY_TIMEOUT_S + PROBE_MARGIN_S),
    ]
    print(f"\nprobes (edge limits at their defaults); load average {bs.load_average()}")
    ok = True
    with RssSampler(pid) as rss:
        for label, probe, expect, deadline in probes:
            before = rss.now()
            start = time.monotonic()
            result, dt = probe(host, port)
            time.sleep(0.5)
            growth = rss.now() - before
            peak = rss.peak(start) - before
            if expect:
                got_ok = set(result.split("/")) <= {expect, "closed"} and result != "closed"
            else:
                got_ok = "still open" not in result and "200" not in result
            met = got_ok and dt <= deadline and growth <= RSS_GROWTH_MB
            ok &= met
            print(f"  {label:<36} {result:<40} in {dt:5.1f} s (deadline {deadline:g} s); RSS "
                  f"{'+' if growth >= 0 else ''}{growth:.0f} MB (peak +{peak:.0f})  "
                  f"{'met' if met else 'MISSED'}")
        status = bs.request(url, "GET", "/healthz", timeout=10)[0]
        print(f"  /healthz after the probes: {status}; RSS {rss.now():.0f} MB")
        ok &= status == 200
    return ok


# --------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model-dir", type=Path, default=None)
    parser.add_argument("--fresh", action="store_true", help="rebuild the cached bundle set")
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--no-backoff", action="store_true",
                        help="clients do not wait Retry-After after a 503")
    parser.add_argument("--largest", action="store_true",
                        help="the largest decision the request limits allow, not the full stroke")
    parser.add_argument("--skip-overload", action="store_true")
    parser.add_argument("--skip-probes", action="store_true")
    parser.add_argument("--env", action="append", default=[],
                        help="extra server setting NAME=VALUE (BUCKETFILL_NAME), repeatable")
    args = parser.parse_args(argv)
    model_dir = args.model_dir or bs.default_bundle_root(args.fresh)
    bundle = bs.load_first_bundle(model_dir)
    env = {"BUCKETFILL_TORCH_THREADS": "1", **bs.server_env(args.env)}
    print(f"cores={os.cpu_count()}; server settings: defaults"
          + "".join(f", {k}={v}" for k, v in env.items()))
    ok = True
    if not args.skip_overload:
        proc, url = bs.start_server(model_dir, env)
        try:
            ok &= run_overload(url, proc.pid, bundle, args.clients, args.seconds,
                               not args.no_backoff, args.largest)
        finally:
            bs.stop_server(proc)
    if not args.skip_probes:
        proc, url = bs.start_server(model_dir, env)
        try:
            ok &= run_probes(url, proc.pid)
        finally:
            bs.stop_server(proc)
    print(f"\n{'every goal met' if ok else 'some goals MISSED'}; load average "
          f"{bs.load_average()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
