"""The edge client's HTTP client of the model service (httpx).

It sends the requests of ``service/schemas.py`` and reads **only** the fields of the edge
client's consumer contract (the pact of ``tests/contract/test_contract_edge_pact.py``; the same
list is in README.md under "What the edge client relies on"):

- ``GET /readyz``: the status code only (200 = ready).
- ``GET /v1/models[/{name}]`` (the start-up check of the token, the model name and the edge's
  settings): ``name``, ``drag_step``, ``depth_map_shape``, ``limits.max_samples``,
  ``limits.max_drag_options`` (of ``models[0]``, the model that answers without a name, for
  ``GET /v1/models``).
- ``POST /v1/decide-transition``: ``decision``, ``scoop.action``, ``scoop_cost``, ``drag_step``,
  ``drag_options[].length``, ``drag_options[].cost``, ``model.version``.
- ``POST /v1/optimise-scoop``: ``action``, ``mean``, ``variance``, ``status``, ``model.version``.
- ``POST /v1/predict``: ``fill[].mean``, ``fill[].variance``.

Every call has a deadline (:attr:`ServiceClientSettings.deadline_s`, or the ``deadline_s`` given
to the call): the attempts, their timeouts and the pauses between them all fit inside it, and the
caller gets an answer or an error by then even if the server trickles its answer (each attempt
runs in a worker thread that the caller waits on for at most the time left). The control calls
are pure computations on the server, so they are idempotent and retried (at most
:attr:`ServiceClientSettings.retries` times, with exponential back-off) on transport errors,
timeouts and 429/502/503/504 answers. Errors:

- :class:`ServiceUnavailable`: unreachable, timed out, or not ready, after the retries (the dig
  loop's fallback takes over).
- :class:`ServiceRejected`: the service refused the request (4xx: bad input, bad token, unknown
  model), with its error message and field.
- :class:`ServiceContractError`: the answer lacks a field of the contract or has the wrong type.

All three are :class:`~bucketfill.core.errors.ServiceError`. A malformed base URL or setting
raises :class:`~bucketfill.core.errors.InputError` at construction.

Units: depth maps and actions in metres, fill factor as a fraction.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeVar
from urllib.parse import urlsplit

import httpx
import numpy as np

from bucketfill.core.errors import InputError, ServiceError

_T = TypeVar("_T")

RETRY_STATUSES = frozenset({429, 502, 503, 504})


class ServiceUnavailable(ServiceError):
    """The service did not answer in time or is not ready (after the bounded retries)."""


class ServiceRejected(ServiceError):
    """The service refused the request (HTTP 4xx); ``status`` and ``code`` are the service's."""

    def __init__(self, message: str, *, status: int, code: str | None = None,
                 field: str | None = None) -> None:
        super().__init__(message, field=field)
        self.status = status
        self.code = code


class ServiceContractError(ServiceError):
    """The service answered outside the contract (a field missing or of the wrong type)."""


@dataclass(frozen=True)
class ServiceClientSettings:
    """Timeouts (s), retries and back-off of the service client.

    - ``connect_timeout_s``: TCP/TLS connect timeout of one attempt.
    - ``read_timeout_s``: read/write timeout of one attempt (the decision is CPU work on the
      server: allow it time).
    - ``deadline_s``: default total time of one call, attempts and pauses included.
    - ``retries``: further attempts of an idempotent call after the first (0 = none).
    - ``backoff_s``: pause before the first retry, doubled for each next one.
    - ``probe_timeout_s``: how long :meth:`ServiceClient.probe` waits for readiness.
    """

    connect_timeout_s: float = 2.0
    read_timeout_s: float = 15.0
    deadline_s: float = 30.0
    retries: int = 2
    backoff_s: float = 0.25
    probe_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("connect_timeout_s", "read_timeout_s", "deadline_s", "probe_timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0:
                raise InputError(f"{name} must be a finite number > 0 (s), got {v!r}",
                                 field=name)
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) \
                or not 0 <= self.retries <= 10:
            raise InputError(f"retries must be an integer in [0, 10], got {self.retries!r}",
                             field="retries")
        b = self.backoff_s
        if isinstance(b, bool) or not isinstance(b, int | float) or not math.isfinite(b) or b < 0:
            raise InputError(f"backoff_s must be a finite number >= 0, got {b!r}",
                             field="backoff_s")


@dataclass(frozen=True)
class TransitionAnswer:
    """``/v1/decide-transition``: ``decision`` in ``{"scoop", "drag"}``, the best scoop action
    now (3,) (m), its cost, the drag step d (m), ``drag_costs`` ``[(length m, cost | None)]`` and
    the answering model's version."""

    decision: str
    action: np.ndarray
    scoop_cost: float
    drag_step: float
    drag_costs: list[tuple[float, float | None]]
    model_version: str
    predicted_fill: float | None = None
    """The model's mean and variance of the fill of the best scoop now (when the service
    sends them)."""
    predicted_var: float | None = None



@dataclass(frozen=True)
class ScoopAnswer:
    """``/v1/optimise-scoop``: action (3,) (m), predicted fill mean and variance, optimiser
    status and the answering model's version."""

    action: np.ndarray
    mean: float
    variance: float
    status: str
    model_version: str



@dataclass(frozen=True)
class ModelFacts:
    """What the start-up check learns of the model that will answer: its ``name``, drag step d
    (m), depth-map shape (H, W) and the service's limits on ``samples`` and on the drag options
    ``remaining_stroke / d`` of a decision (the edge checks its settings against them before
    anything moves)."""

    name: str
    drag_step: float
    depth_map_shape: tuple[int, int]
    max_samples: int
    max_drag_options: int
    action_bounds: tuple[tuple[float, float], ...] | None = None
    """The model's scoop-action box [[min, max]] × 3 (m), when the service reports it."""


@dataclass(frozen=True)
class FillAnswer:
    """One ``/v1/predict`` fill prediction: mean fill factor (fraction) and its variance."""

    mean: float
    variance: float


def check_base_url(url: Any) -> str:
    """Validate a service base URL (``http(s)://host[:port][/prefix]``); returns it without a
    trailing slash. Raises :class:`InputError` naming what is wrong."""
    if not isinstance(url, str) or not url.strip():
        raise InputError("service URL must be a non-empty string", field="service")
    text = url.strip()
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError as err:
        raise InputError(f"malformed service URL {text!r}: {err}", field="service") from None
    if parts.scheme not in ("http", "https"):
        raise InputError(f"malformed service URL {text!r}: the scheme must be http or https",
                         field="service")
    if not parts.hostname:
        raise InputError(f"malformed service URL {text!r}: no host", field="service")
    if port == 0:
        raise InputError(f"malformed service URL {text!r}: port 0", field="service")
    if parts.query or parts.fragment:
        raise InputError(f"malformed service URL {text!r}: no query or fragment allowed",
                         field="service")
    if parts.username is not None or parts.password is not None:
        host = parts.hostname + (f":{port}" if port else "")
        raise InputError(f"the service URL must not carry credentials (user:password@ before "
                         f"{host}): give the bearer token with --token or BUCKETFILL_TOKEN",
                         field="service")
    return text.rstrip("/")


# ------------------------------------------------------------------------------ parsing


def _get(data: Any, path: str) -> Any:
    cur = data
    for key in path.split("."):
        if not isinstance(cur, dict) or key not in cur:
            raise ServiceContractError(f"the service's answer lacks {path!r}", field=path)
        cur = cur[key]
    return cur


def _number(value: Any, path: str, *, nullable: bool = False) -> float | None:
    if value is None and nullable:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) \
            or not math.isfinite(float(value)):
        raise ServiceContractError(f"the service's {path!r} is not a finite number: {value!r}",
                                   field=path)
    return float(value)


def _num(data: Any, path: str) -> float:
    return float(_number(_get(data, path), path) or 0.0)


def _action(value: Any, path: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3:
        raise ServiceContractError(f"the service's {path!r} is not 3 numbers: {value!r}",
                                   field=path)
    return np.array([_number(v, f"{path}.{i}") for i, v in enumerate(value)], dtype=float)


def _choice(data: Any, path: str, allowed: Sequence[str]) -> str:
    v = _get(data, path)
    if v not in allowed:
        raise ServiceContractError(f"the service's {path!r} is {v!r}, not one of {list(allowed)}",
                                   field=path)
    return str(v)


def _text(data: Any, path: str) -> str:
    v = _get(data, path)
    if not isinstance(v, str):
        raise ServiceContractError(f"the service's {path!r} is not a string", field=path)
    return v


def _soil(depth_map: Any, soil_state: Any) -> dict[str, Any]:
    """The soil part of a request: exactly one of a depth map (H, W) or a soil state (n_s,)."""
    if (depth_map is None) == (soil_state is None):
        raise InputError("give exactly one of depth_map and soil_state", field="depth_map")
    if depth_map is not None:
        dm = np.asarray(depth_map, dtype=float)
        if dm.ndim != 2 or dm.size == 0 or not np.all(np.isfinite(dm)):
            raise InputError(f"depth_map must be a finite non-empty 2-D array, got shape "
                             f"{dm.shape}", field="depth_map")
        return {"depth_map": dm.tolist()}
    s = np.asarray(soil_state, dtype=float)
    if s.ndim != 1 or s.size == 0 or not np.all(np.isfinite(s)):
        raise InputError("soil_state must be a finite non-empty 1-D array", field="soil_state")
    return {"soil_state": s.tolist()}


MAX_ARM_LENGTH = 100.0
"""The largest penetration depth or dragged length the service takes (m)."""


def _arm(penetration_depth: float | None, dragged_length: float | None) -> dict[str, float]:
    """The arm-state fields of a request (those given; each finite and >= 0, m)."""
    out = {}
    for name, value in (("penetration_depth", penetration_depth),
                        ("dragged_length", dragged_length)):
        if value is not None:
            out[name] = _finite_arg(value, name, 0.0)
            if out[name] > MAX_ARM_LENGTH:
                raise InputError(f"{name} must be at most {MAX_ARM_LENGTH:g} m, got {value!r}",
                                 field=name)
    return out


def _finite_arg(value: Any, field: str, lo: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer) \
            or not math.isfinite(float(value)) or (lo is not None and value < lo):
        limit = f" >= {lo}" if lo is not None else ""
        raise InputError(f"{field} must be a finite number{limit}, got {value!r}", field=field)
    return float(value)


# ------------------------------------------------------------------------------ client


class ServiceClient:
    """Client of the model service at ``base_url`` (``http://host:port``).

    ``token``: bearer token for ``/v1`` (when the service has authentication on); ``model``: the
    bundle-set name to ask (default the service's first active one); ``settings``:
    :class:`ServiceClientSettings`; ``transport``: an httpx transport (tests).
    """

    def __init__(
        self,
        base_url: str,
        *,
        token: str | None = None,
        model: str | None = None,
        settings: ServiceClientSettings | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = check_base_url(base_url)
        if token is not None and (not isinstance(token, str) or not token.strip()):
            raise InputError("token must be a non-empty string", field="token")
        if model is not None and (not isinstance(model, str) or not model.strip()):
            raise InputError("model must be a non-empty string", field="model")
        if settings is not None and not isinstance(settings, ServiceClientSettings):
            raise InputError("settings must be a ServiceClientSettings", field="settings")
        self.settings = settings or ServiceClientSettings()
        self.model = model
        headers = {"Accept": "application/json"}
        if token is not None:
            headers["Authorization"] = f"Bearer {token.strip()}"
        self._http = httpx.Client(base_url=self.base_url, headers=headers, transport=transport,
                                  follow_redirects=False)
        self.calls = 0
        self.last_latency_s: float | None = None

    # -- lifecycle --------------------------------------------------------------------------

    def close(self) -> None:
        """Close the connection pool. Safe to call twice."""
        self._http.close()

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- transport --------------------------------------------------------------------------

    def _timeout(self, left: float, read_s: float | None = None) -> httpx.Timeout:
        s = self.settings
        read = max(1e-3, min(s.read_timeout_s if read_s is None else read_s, left))
        conn = max(1e-3, min(s.connect_timeout_s, left))
        return httpx.Timeout(connect=conn, read=read, write=read, pool=conn)

    def _attempt(self, method: str, path: str, body: dict[str, Any] | None,
                 left: float, read_s: float | None = None) -> httpx.Response:
        """One request, waited on for at most ``left`` seconds (in a worker thread)."""
        fut: Future[httpx.Response] = Future()

        def work() -> None:
            try:
                fut.set_result(self._http.request(method, path, json=body,
                                                  timeout=self._timeout(left, read_s)))
            except BaseException as err:  # handed to the waiting caller
                fut.set_exception(err)

        threading.Thread(target=work, name="bucketfill-service-call", daemon=True).start()
        try:
            return fut.result(timeout=left)
        except TimeoutError:
            raise httpx.ReadTimeout(f"no answer within {left:.3g} s") from None

    def _call(self, method: str, path: str, body: dict[str, Any] | None, *,
              idempotent: bool, deadline_s: float | None,
              parse: Callable[[Any], _T], read_s: float | None = None) -> _T:
        """One call within its deadline. ``read_s`` overrides the settings' read timeout of
        each attempt (the start-up checks wait by their own budget, not by the control calls'
        ``--deadline``)."""
        s = self.settings
        budget = s.deadline_s if deadline_s is None else _finite_arg(deadline_s, "deadline_s",
                                                                     1e-3)
        t0 = time.monotonic()
        end = t0 + budget
        attempts = 1 + (s.retries if idempotent else 0)
        pause = s.backoff_s
        last = "no attempt made"
        made = 0
        timed_out = False
        for k in range(attempts):
            left = end - time.monotonic()
            if left <= 0:
                break
            self.calls += 1
            made += 1
            timed_out = False
            try:
                resp = self._attempt(method, path, body, left, read_s)
            except httpx.TimeoutException as err:
                last = f"timed out ({err})"
                timed_out = True
            except httpx.TransportError as err:
                last = f"unreachable ({type(err).__name__}: {err})"
            else:
                if resp.status_code < 400:
                    self.last_latency_s = time.monotonic() - t0
                    try:
                        data = resp.json()
                    except ValueError:
                        raise ServiceContractError(
                            f"{method} {path}: the answer is not JSON") from None
                    return parse(data)
                code, message, fld = _error_fields(resp)
                last = f"HTTP {resp.status_code}" + (f" {code}" if code else "") + \
                    f": {message}"
                if resp.status_code not in RETRY_STATUSES:
                    if resp.status_code < 500:
                        raise ServiceRejected(f"{method} {path} refused: {last}",
                                              status=resp.status_code, code=code, field=fld)
                    raise ServiceError(f"{method} {path} failed: {last}", field=fld)
            if k + 1 < attempts:
                if end - time.monotonic() <= pause:
                    break
                time.sleep(pause)
                pause *= 2
        elapsed = time.monotonic() - t0
        if timed_out and elapsed >= budget:
            raise ServiceUnavailable(
                f"service {self.base_url} gave no answer to {method} {path} within {budget:g} "
                f"s: {last}")
        # not the deadline: say how many attempts failed and how long they took
        raise ServiceUnavailable(
            f"service {self.base_url} failed {method} {path} {made} time"
            f"{'s' if made != 1 else ''} in {elapsed:.2g} s (deadline {budget:g} s): {last}")

    # -- calls ------------------------------------------------------------------------------

    def is_ready(self, deadline_s: float | None = None) -> bool:
        """One readiness check (``GET /readyz``): True on 200, False on a 503 "not ready".

        Raises :class:`ServiceUnavailable` if the service does not answer at all.
        """
        budget = self.settings.probe_timeout_s if deadline_s is None else deadline_s
        try:
            return self._call("GET", "/readyz", None, idempotent=False, deadline_s=budget,
                              parse=lambda _data: True, read_s=budget)
        except ServiceUnavailable as err:
            if "HTTP 503" in str(err):
                return False
            raise

    def probe(self, timeout_s: float | None = None) -> None:
        """Wait until the service is ready, at most ``timeout_s`` (default
        ``probe_timeout_s``); raise :class:`ServiceUnavailable` naming why not."""
        budget = self.settings.probe_timeout_s if timeout_s is None else _finite_arg(
            timeout_s, "timeout_s", 1e-3)
        end = time.monotonic() + budget
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise ServiceUnavailable(f"service {self.base_url} is not ready after "
                                         f"{budget:g} s (GET /readyz answers 503)")
            try:
                if self.is_ready(deadline_s=left):
                    return
            except ServiceUnavailable as err:
                detail = err.message.split(": ", 1)[-1]
                if detail.startswith("timed out"):
                    raise ServiceUnavailable(f"service {self.base_url} gave no answer to GET "
                                             f"/readyz within {budget:g} s") from None
                if detail.startswith("unreachable (") and detail.endswith(")"):
                    detail = detail[len("unreachable ("):-1]
                raise ServiceUnavailable(f"service {self.base_url} is unreachable: "
                                         f"{detail}") from None
            time.sleep(min(0.2, max(0.0, end - time.monotonic())))

    def wait_ready(self, timeout_s: float, *, max_pause_s: float = 2.0,
                   on_wait: Callable[[str], None] | None = None) -> float:
        """Wait until the service is ready, at most ``timeout_s`` (s), for a client that may
        start before the service (a container start without ordering): ``GET /readyz`` is
        asked again, with back-off (``backoff_s``, doubled per try, at most ``max_pause_s``),
        while the service is unreachable (refused, its name not resolvable yet), does not answer
        within ``probe_timeout_s``, or answers 503. ``on_wait`` gets one line when the first
        try finds it not ready. Returns the seconds waited. Raises
        :class:`ServiceUnavailable` after ``timeout_s`` naming the last reason, and at once
        (:class:`ServiceRejected` / :class:`ServiceError`) on an answer that waiting does not
        change (e.g. 404: no such route at that URL)."""
        budget = _finite_arg(timeout_s, "timeout_s", 1e-3)
        pause_cap = _finite_arg(max_pause_s, "max_pause_s", 1e-3)
        t0 = time.monotonic()
        end = t0 + budget
        pause = min(max(self.settings.backoff_s, 0.05), pause_cap)
        told = False
        last = "no attempt made"
        while True:
            left = end - time.monotonic()
            if left > 1e-3:
                try:
                    if self.is_ready(deadline_s=min(left, self.settings.probe_timeout_s)):
                        return time.monotonic() - t0
                    last = "GET /readyz answers 503 (not ready)"
                except ServiceUnavailable as err:
                    last = err.message.split(": ", 1)[-1]
            left = end - time.monotonic()
            if left <= 1e-3:
                raise ServiceUnavailable(f"service {self.base_url} is not ready after "
                                         f"{budget:g} s: {last}")
            if not told and on_wait is not None:
                on_wait(f"service {self.base_url} is not ready yet ({last}); waiting up to "
                        f"{budget:g} s")
                told = True
            time.sleep(min(pause, left))
            pause = min(pause * 2, pause_cap)

    def check_access(self, deadline_s: float | None = None) -> ModelFacts:
        """Check, before anything moves, that the ``/v1`` API accepts this client's token and
        knows its model: ``GET /v1/models/{model}`` (or ``GET /v1/models`` when no model is
        named; its first model is the one that answers requests without a name). Returns the
        :class:`ModelFacts` of that model. Raises :class:`ServiceRejected` (401/403: the token;
        404: no such model), :class:`ServiceUnavailable` or :class:`ServiceContractError`."""
        named = self.model is not None
        path = f"/v1/models/{self.model}" if named else "/v1/models"
        budget = self.settings.probe_timeout_s if deadline_s is None else deadline_s
        return self._call("GET", path, None, idempotent=True, deadline_s=budget,
                          parse=lambda data: _parse_facts(data, named=named), read_s=budget)

    def _with_model(self, body: dict[str, Any]) -> dict[str, Any]:
        if self.model is not None:
            body["model"] = self.model
        return body

    def decide_transition(
        self,
        *,
        target_fill: float,
        remaining_stroke: float,
        depth_map: Any = None,
        soil_state: Any = None,
        samples: int | None = None,
        deadline_s: float | None = None,
        penetration_depth: float | None = None,
        dragged_length: float | None = None,
    ) -> TransitionAnswer:
        """Scoop now or drag one more step, for a depth map (H, W) (m) or a soil state (n_s,);
        ``target_fill`` a fraction, ``remaining_stroke`` (m); the arm's penetration depth and
        dragged length (m) for a model that reads them (sent when given)."""
        body = _soil(depth_map, soil_state)
        body.update(_arm(penetration_depth, dragged_length))
        body["target_fill"] = _finite_arg(target_fill, "target_fill")
        body["remaining_stroke"] = _finite_arg(remaining_stroke, "remaining_stroke", 0.0)
        if samples is not None:
            if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
                raise InputError(f"samples must be an integer >= 1, got {samples!r}",
                                 field="samples")
            body["samples"] = samples
        return self._call("POST", "/v1/decide-transition", self._with_model(body),
                          idempotent=True, deadline_s=deadline_s, parse=_parse_transition)

    def optimise_scoop(
        self,
        *,
        target_fill: float,
        depth_map: Any = None,
        soil_state: Any = None,
        deadline_s: float | None = None,
        penetration_depth: float | None = None,
        dragged_length: float | None = None,
    ) -> ScoopAnswer:
        """The optimal scoop for a depth map (H, W) (m) or a soil state (n_s,) (and the arm's
        penetration depth and dragged length, m, when given)."""
        body = _soil(depth_map, soil_state)
        body.update(_arm(penetration_depth, dragged_length))
        body["target_fill"] = _finite_arg(target_fill, "target_fill")
        return self._call("POST", "/v1/optimise-scoop", self._with_model(body),
                          idempotent=True, deadline_s=deadline_s, parse=_parse_scoop)

    def predict_fill(
        self,
        actions: Any,
        *,
        depth_maps: Sequence[Any] | None = None,
        soil_states: Sequence[Any] | None = None,
        deadline_s: float | None = None,
        penetration_depths: Sequence[float] | None = None,
        dragged_lengths: Sequence[float] | None = None,
    ) -> list[FillAnswer]:
        """Predicted fill (mean, variance) of each (soil, action (3,)) pair; with the arm's
        penetration depth and dragged length (m) of each pair for a model that reads them."""
        acts = np.asarray(actions, dtype=float)
        if acts.ndim != 2 or acts.shape[1] != 3 or len(acts) == 0 \
                or not np.all(np.isfinite(acts)):
            raise InputError(f"actions must be finite (n, 3), got shape {acts.shape}",
                             field="actions")
        soils = depth_maps if depth_maps is not None else soil_states
        if (depth_maps is None) == (soil_states is None) or soils is None \
                or len(soils) != len(acts):
            raise InputError("give depth_maps or soil_states, one per action", field="actions")
        arms: list[tuple[float | None, float | None]] = [(None, None)] * len(acts)
        if penetration_depths is not None or dragged_lengths is not None:
            if penetration_depths is None or dragged_lengths is None \
                    or len(penetration_depths) != len(acts) \
                    or len(dragged_lengths) != len(acts):
                raise InputError("give penetration_depths and dragged_lengths, one per action",
                                 field="penetration_depths")
            arms = list(zip(penetration_depths, dragged_lengths, strict=True))
        items = []
        for soil, u, (depth, dragged) in zip(soils, acts, arms, strict=True):
            item = _soil(soil if depth_maps is not None else None,
                         soil if soil_states is not None else None)
            item.update(_arm(depth, dragged))
            item["action"] = u.tolist()
            items.append(item)
        n = len(items)
        return self._call("POST", "/v1/predict", self._with_model({"fill": items}),
                          idempotent=True, deadline_s=deadline_s,
                          parse=lambda data: _parse_predict(data, n))


def _error_fields(resp: httpx.Response) -> tuple[str | None, str, str | None]:
    """``(code, message, field)`` of the service's one error shape, or the raw text."""
    try:
        err = resp.json().get("error")
        return (str(err.get("code")) if err.get("code") else None, str(err["message"]),
                err.get("field") if isinstance(err.get("field"), str) else None)
    except (ValueError, AttributeError, KeyError, TypeError):
        text = resp.text.strip().splitlines()[0][:200] if resp.text.strip() else ""
        return None, text or resp.reason_phrase, None


def _parse_transition(data: Any) -> TransitionAnswer:
    options = _get(data, "drag_options")
    if not isinstance(options, list):
        raise ServiceContractError("the service's 'drag_options' is not a list",
                                   field="drag_options")
    costs: list[tuple[float, float | None]] = []
    for i, o in enumerate(options):
        length = float(_number(_get(o, "length"), f"drag_options.{i}.length") or 0.0)
        costs.append((length, _number(_get(o, "cost"), f"drag_options.{i}.cost",
                                      nullable=True)))
    return TransitionAnswer(
        decision=_choice(data, "decision", ("scoop", "drag")),
        action=_action(_get(data, "scoop.action"), "scoop.action"),
        scoop_cost=_num(data, "scoop_cost"),
        drag_step=_num(data, "drag_step"),
        drag_costs=costs,
        model_version=_text(data, "model.version"),
        predicted_fill=_optional_number(data, "scoop", "mean"),
        predicted_var=_optional_number(data, "scoop", "variance"),
    )


def _optional_number(data: Any, *keys: str) -> float | None:
    """A finite number at ``data[k0][k1]...``, or None when absent or not a finite number."""
    for k in keys:
        if not isinstance(data, dict) or k not in data:
            return None
        data = data[k]
    if isinstance(data, bool) or not isinstance(data, int | float) \
            or not math.isfinite(float(data)):
        return None
    return float(data)


def _parse_scoop(data: Any) -> ScoopAnswer:
    return ScoopAnswer(
        action=_action(_get(data, "action"), "action"),
        mean=_num(data, "mean"),
        variance=_num(data, "variance"),
        status=_choice(data, "status", ("converged", "max_iter", "failed")),
        model_version=_text(data, "model.version"),
    )


def _count(data: Any, path: str, lo: int) -> int:
    v = _get(data, path)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ServiceContractError(f"the service's {path!r} is not an integer >= {lo}: {v!r}",
                                   field=path)
    return v


def _parse_facts(data: Any, *, named: bool) -> ModelFacts:
    info = data
    if not named:
        models = _get(data, "models")
        if not isinstance(models, list) or not models:
            raise ServiceContractError("the service's 'models' is not a non-empty list",
                                       field="models")
        info = models[0]
    shape = _get(info, "depth_map_shape")
    if not isinstance(shape, list) or len(shape) != 2 or any(
            isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in shape):
        raise ServiceContractError(f"the service's 'depth_map_shape' is not [H, W]: {shape!r}",
                                   field="depth_map_shape")
    step = _num(info, "drag_step")
    if not step > 0:
        raise ServiceContractError(f"the service's 'drag_step' is not > 0: {step!r}",
                                   field="drag_step")
    box = info.get("action_bounds") if isinstance(info, dict) else None
    bounds = None
    if box is not None:
        arr = np.asarray(box, dtype=float) if isinstance(box, list) else np.empty(0)
        if arr.shape != (3, 2) or not np.all(np.isfinite(arr)) or np.any(arr[:, 0] > arr[:, 1]):
            raise ServiceContractError(f"the service's 'action_bounds' is not [[min, max]] × 3: "
                                       f"{box!r}", field="action_bounds")
        bounds = tuple((float(arr[i, 0]), float(arr[i, 1])) for i in range(3))
    return ModelFacts(name=_text(info, "name"), drag_step=step,
                      depth_map_shape=(int(shape[0]), int(shape[1])),
                      max_samples=_count(info, "limits.max_samples", 1),
                      max_drag_options=_count(info, "limits.max_drag_options", 0),
                      action_bounds=bounds)


def _parse_predict(data: Any, n: int) -> list[FillAnswer]:
    fill = _get(data, "fill")
    if not isinstance(fill, list) or len(fill) != n:
        raise ServiceContractError(f"the service's 'fill' is not a list of {n} predictions",
                                   field="fill")
    return [FillAnswer(mean=_num(f, "mean"), variance=_num(f, "variance")) for f in fill]


__all__ = [
    "FillAnswer",
    "ModelFacts",
    "ScoopAnswer",
    "ServiceClient",
    "ServiceClientSettings",
    "ServiceContractError",
    "ServiceRejected",
    "ServiceUnavailable",
    "TransitionAnswer",
    "check_base_url",
]
