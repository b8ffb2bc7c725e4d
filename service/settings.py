"""Settings of the model service, read from ``BUCKETFILL_*`` environment variables.

Every knob of the service lives here (one settings object, no scattered literals). The names are
the field names upper-cased with the ``BUCKETFILL_`` prefix, e.g. ``BUCKETFILL_MODEL_DIR``,
``BUCKETFILL_AUTH_TOKENS`` (comma-separated or a JSON list). README.md lists them (the model
service's "Settings").
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from bucketfill.core.errors import InputError
from bucketfill.core.limits import check_target


class ServiceSettings(BaseSettings):
    """Configuration of one service process (each uvicorn worker reads its own copy)."""

    model_config = SettingsConfigDict(env_prefix="BUCKETFILL_", extra="ignore", frozen=True)

    model_dir: Path = Field(
        description="Root of the bundle sets, laid out as MODEL_DIR/<name>/<version>/."
    )
    host: str = Field("127.0.0.1", description="Interface uvicorn binds to.")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0 = any free port).")
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes.")
    log_level: Literal["critical", "error", "warning", "info", "debug", "trace"] = Field(
        "info", description="uvicorn and service log level."
    )
    torch_threads: int = Field(
        1, ge=1, le=256, description="torch intra-op threads per worker (torch.set_num_threads)."
    )
    solo_torch_threads: int = Field(
        1,
        ge=0,
        le=256,
        description="torch intra-op threads of model work that starts while no other model "
        "work runs in this worker process, so that a lone request (a dig loop's decision) "
        "can use the cores that concurrent ones share; at least torch_threads (the default, 1: "
        "the rule off); 0: the CPUs this process may use divided by workers. Off by default "
        "because a lone request on two threads gained nothing measurable over HTTP on a quiet "
        "2-core machine and, with another process busy on the second core, took 1.3-2.6 s "
        "instead of 44 ms (each parallel operation waits for its descheduled thread).",
    )
    thread_pool_size: int = Field(
        8, ge=1, le=1024, description="Threads that run model work (endpoints) concurrently."
    )
    auth_tokens: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Bearer tokens accepted on /v1 (comma-separated); empty = authentication off.",
    )
    max_body_bytes: int = Field(
        1_048_576, ge=1, description="Largest request body accepted (bytes); larger gets 413."
    )
    max_batch: int = Field(
        256, ge=1, description="Most items in one /v1/predict batch (fill and soil each)."
    )
    max_samples: int = Field(
        256, ge=1, description="Most importance samples a /v1/decide-transition may ask for."
    )
    max_drag_options: int = Field(
        64,
        ge=1,
        description="Most drag options (remaining_stroke / drag_step) a decision may weigh.",
    )
    max_trajectory_points: int = Field(
        1000, ge=2, description="Most points of a scoop trajectory /v1/optimise-scoop samples."
    )
    request_timeout_s: float = Field(
        30.0, gt=0, description="A request still running after this many seconds gets 503."
    )
    load_in_background: bool = Field(
        True,
        description="Load the bundles in a background thread at start (liveness answers at "
        "once, readiness once loaded); false = load before accepting connections.",
    )
    keep_alive_s: int = Field(5, ge=1, description="HTTP keep-alive timeout (uvicorn).")
    model_concurrency: int = Field(
        2,
        ge=1,
        le=1024,
        description="Heavy requests of one model (optimise-scoop, decide-transition) running "
        "its model work at once, per worker process (its heavy admission lane); keep the sum "
        "of model_concurrency + light_concurrency over the models at most thread_pool_size so "
        "that every admitted request finds a thread.",
    )
    model_queue: int = Field(
        8,
        ge=0,
        le=10_000,
        description="Heavy requests of one model waiting for a slot of its heavy lane (per "
        "worker process); one more is refused at once with 503 overloaded and Retry-After.",
    )
    model_queue_wait_s: float = Field(
        0.5,
        gt=0,
        description="The longest a request waits for a slot of its model's lane (heavy or "
        "light): one whose wait the lane's recent work time puts over it is refused at once, "
        "one still waiting at it leaves, both with 503 overloaded and Retry-After (503 "
        "timeout if its deadline, request_timeout_s, comes first).",
    )
    model_processes: int = Field(
        1,
        ge=0,
        le=64,
        description="Child processes per worker that run decide-transition when it would run "
        "beside other model work of the worker (a lone decision stays in its thread): two "
        "decisions on two threads of one process share its interpreter lock, in two processes "
        "they do not. Each child loads the bundle sets it decides with (~0.25 GB RSS more at "
        "the default sizes); admission and the deadline stay the worker's. 0: off, every "
        "decision in the worker's threads (a one-rig service that never decides two at once "
        "loses nothing).",
    )
    light_concurrency: int = Field(
        2,
        ge=1,
        le=1024,
        description="Light requests of one model (predict, a few ms of model work) running at "
        "once, per worker process, in a light admission lane beside the heavy one, so that a "
        "predict never waits behind, nor is refused because of, optimise-scoop or "
        "decide-transition; model_concurrency + light_concurrency must not exceed "
        "thread_pool_size (a predict must find a thread while the heavy lane is full).",
    )
    light_queue: int = Field(
        8,
        ge=0,
        le=10_000,
        description="Light requests of one model waiting for a slot of its light lane (per "
        "worker process, each for model_queue_wait_s at most); one more is refused at once "
        "with 503 overloaded and Retry-After.",
    )
    retry_after_s: int = Field(
        1, ge=0, le=3600, description="Retry-After (s) of a 503 overloaded answer."
    )
    max_header_bytes: int = Field(
        32_768,
        ge=1024,
        description="Largest request head (request line and headers, bytes); larger gets 431 "
        "and the connection is closed.",
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="A connection must deliver a complete request head within this many "
        "seconds of opening (or of a new request's first byte), else 408 and closed.",
    )
    body_timeout_s: float = Field(
        10.0,
        gt=0,
        description="A request body must arrive in full within this many seconds of its head, "
        "else 408 and the connection is closed.",
    )
    decision_sampler: str = Field(
        "quadrature",
        description="How /v1/decide-transition integrates over the soil state after a drag "
        "when the request gives no samples (ControlSettings.sampler): 'quadrature', the "
        "quadrature rule of decision_quadrature_rule (a fixed node count, the fast path), or "
        "'importance', the "
        "method's importance sampling with the controller's default sample count. A request "
        "that gives samples is decided by importance sampling with that many per drag option.",
    )
    decision_hessian: str = Field(
        "analytic",
        description="How the scoop optimiser of /v1/optimise-scoop and /v1/decide-transition "
        "takes the Newton step's derivatives (ControlSettings.hessian): 'analytic', in closed "
        "form from the fill model (the fast path), 'fd', forward differences of autograd "
        "gradients (the earlier path), or 'autograd', exact second-order autograd.",
    )
    decision_warm_start: str = Field(
        "predicted",
        description="Where the look-ahead samples of /v1/decide-transition start their scoop "
        "optimisation (ControlSettings.warm_start): 'option', at their drag option's optimum, "
        "or 'predicted', at that optimum moved to first order with the sample's soil state "
        "(fewer Newton iterations to the same optimum).",
    )
    decision_starts: str = Field(
        "amortised",
        description="Where the scoop optimiser of /v1/optimise-scoop and /v1/decide-transition "
        "starts a problem (ControlSettings.starts): 'amortised', at the optimum of its nearest "
        "training state solved once per 0.05 of target (the fast path; the first request at a "
        "new target solves that target's table, a few tenths of a second at the default "
        "sizes), or 'training', the method's multi-start from training samples.",
    )
    decision_engine: str = Field(
        "compiled",
        description="What runs the scoop optimiser's analytic Newton loop "
        "(ControlSettings.engine): 'compiled', the same iteration compiled by numba (the fast "
        "path; the same optima to round-off), or 'numpy', the loop of numpy operations.",
    )
    decision_quadrature_rule: str = Field(
        "degree7",
        description="The quadrature rule of the 'quadrature' sampler over the soil state "
        "(ControlSettings.quadrature_rule): 'degree7', for two soil components a 12-node rule "
        "exact to total degree 7 under the bivariate normal (the fast path; the product rule "
        "for other component counts), or 'product', the 5-per-component Gauss–Hermite product "
        "rule (25 nodes for two components).",
    )
    decision_lookahead_precision: str = Field(
        "float32",
        description="The precision of the soil models' triangular solves in the drag "
        "look-ahead of /v1/decide-transition (ControlSettings.lookahead_precision): 'float32' "
        "(the fast path: half the time of those solves; the same decisions as 'float64' on the "
        "recorded requests, option costs within 0.01 of a standard error) or 'float64'.",
    )
    prepare_targets: Annotated[list[float], NoDecode] = Field(
        default_factory=list,
        description="Target fills (fractions, comma-separated) whose amortised-start tables "
        "(decision_starts 'amortised') are solved when a bundle loads, before it serves, so "
        "that the first decision at those targets does not solve them (a few tenths of a "
        "second each at the default sizes); empty: each target's table is solved by its first "
        "request.",
    )
    max_connections: int = Field(
        512,
        ge=1,
        description="Open HTTP connections per worker process; a request on a connection "
        "beyond them gets 503 overloaded and the connection is closed.",
    )

    @field_validator("*")
    @classmethod
    def _known_option(cls, value: Any, info: ValidationInfo) -> Any:
        """A ``decision_<field>`` setting takes the values of ``ControlSettings.<field>``."""
        name = str(info.field_name)
        if not name.startswith("decision_"):
            return value
        options = control_options(name.removeprefix("decision_"))
        if value not in options:
            raise ValueError(f"must be one of {', '.join(options)}, got {value!r}")
        return value

    @field_validator("light_concurrency")
    @classmethod
    def _lanes_fit_the_pool(cls, value: int, info: ValidationInfo) -> int:
        """A model's heavy and light slots together fit the worker-thread pool, so that a
        predict finds a thread while the heavy lane is full."""
        heavy, pool = info.data.get("model_concurrency"), info.data.get("thread_pool_size")
        if isinstance(heavy, int) and isinstance(pool, int) and heavy + value > pool:
            raise ValueError(
                f"model_concurrency ({heavy}) + light_concurrency ({value}) must not exceed "
                f"thread_pool_size ({pool}): a predict would wait for a thread behind heavy work")
        return value

    @field_validator("prepare_targets", mode="before")
    @classmethod
    def _split_targets(cls, value: object) -> object:
        if isinstance(value, str):
            return [t.strip() for t in value.split(",") if t.strip()]
        return value

    @field_validator("prepare_targets")
    @classmethod
    def _targets_in_range(cls, value: list[float]) -> list[float]:
        return [check_target(v, field="prepare_targets") for v in value]

    @field_validator("auth_tokens", mode="before")
    @classmethod
    def _split_tokens(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                import json

                return json.loads(text)
            return [t.strip() for t in text.split(",") if t.strip()]
        return value

    @field_validator("auth_tokens")
    @classmethod
    def _tokens_not_blank(cls, value: list[str]) -> list[str]:
        for token in value:
            if not token or token != token.strip() or len(token) < 8:
                raise ValueError("every auth token must be at least 8 non-blank characters")
        return value

    def decision_fields(self) -> dict[str, Any]:
        """The ``ControlSettings`` fields the ``decision_<field>`` settings set."""
        return {name.removeprefix("decision_"): getattr(self, name)
                for name in type(self).model_fields if name.startswith("decision_")}

    def solo_threads(self) -> int:
        """The torch threads of model work that runs alone (``solo_torch_threads`` resolved)."""
        if self.solo_torch_threads:
            return max(self.torch_threads, self.solo_torch_threads)
        try:
            cpus = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):  # pragma: no cover - not Linux
            cpus = os.cpu_count() or 1
        return max(self.torch_threads, cpus // self.workers)

    @property
    def auth_enabled(self) -> bool:
        """True when at least one bearer token is configured."""
        return bool(self.auth_tokens)


def control_options(name: str) -> tuple[str, ...]:
    """The values a ``ControlSettings`` field of a ``Literal`` type takes (``"sampler"``:
    the decision paths the service can run; ``"hessian"``: the optimiser's derivatives)."""
    import typing

    from bucketfill.models.control import ControlSettings

    return tuple(typing.get_args(typing.get_type_hints(ControlSettings)[name]))


def decision_samplers() -> tuple[str, ...]:
    """The values of ``ControlSettings.sampler``: the decision paths the service can run."""
    return control_options("sampler")


def load_settings(**overrides: object) -> ServiceSettings:
    """Read the settings from the environment, ``overrides`` taking precedence.

    Raises :class:`InputError` naming the first invalid setting.
    """
    try:
        return ServiceSettings(**overrides)  # type: ignore[arg-type]
    except ValidationError as exc:
        err = exc.errors()[0]
        name = ".".join(str(p) for p in err["loc"]) or "settings"
        raise InputError(
            f"invalid setting {name} (env BUCKETFILL_{name.upper()}): {err['msg']}", field=name
        ) from exc
