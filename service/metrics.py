"""Prometheus metrics of one service process (``GET /metrics``).

Each app owns its own :class:`prometheus_client.CollectorRegistry`, so several apps (tests) never
share counters. With several uvicorn workers each worker reports its own numbers.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

# request-duration buckets (seconds): dense around the predict / decide-transition goals
DURATION_BUCKETS = (
    0.001, 0.0025, 0.005, 0.0075, 0.01, 0.025, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)

CONTENT_TYPE = CONTENT_TYPE_LATEST


class ServiceMetrics:
    """The service's metrics, registered in a private registry."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.request_duration = Histogram(
            "bucketfill_http_request_duration_seconds",
            "Time to answer an HTTP request, by method, route template and status.",
            ["method", "route", "status"],
            buckets=DURATION_BUCKETS,
            registry=self.registry,
        )
        self.in_flight = Gauge(
            "bucketfill_http_requests_in_flight",
            "HTTP requests being answered now.",
            registry=self.registry,
        )
        self.model_info = Gauge(
            "bucketfill_model_info",
            "1 for each active model (name, version).",
            ["name", "version"],
            registry=self.registry,
        )
        self.decisions = Counter(
            "bucketfill_decisions",
            "Transition decisions answered, by model and outcome (scoop or drag).",
            ["model", "outcome"],
            registry=self.registry,
        )
        self.decision_runs = Counter(
            "bucketfill_decision_runs",
            "Transition decisions computed, by model and where: 'thread' (the worker's thread), "
            "'child' (a decision process, model_processes), 'thread_after_child' (in the "
            "thread after its child died).",
            ["model", "where"],
            registry=self.registry,
        )
        self.optimiser_results = Counter(
            "bucketfill_optimiser_results",
            "Scoop optimisations run, by model, endpoint and status.",
            ["model", "endpoint", "status"],
            registry=self.registry,
        )
        self.optimiser_failures = Counter(
            "bucketfill_optimiser_failures",
            "Scoop optimisations that ended with status 'failed', by model and endpoint.",
            ["model", "endpoint"],
            registry=self.registry,
        )
        self.reloads = Counter(
            "bucketfill_model_reloads",
            "Model loads and reloads, by model name and outcome (ok or failed).",
            ["name", "outcome"],
            registry=self.registry,
        )

    def set_active(self, name: str, old_version: str | None, new_version: str) -> None:
        """Point the model-info gauge of ``name`` at ``new_version``."""
        if old_version is not None and old_version != new_version:
            try:
                self.model_info.remove(name, old_version)
            except KeyError:
                pass
        self.model_info.labels(name=name, version=new_version).set(1)

    def record_optimiser(self, model: str, endpoint: str, status: str) -> None:
        """Count one optimiser result; a 'failed' one also counts as a failure."""
        self.optimiser_results.labels(model=model, endpoint=endpoint, status=status).inc()
        if status == "failed":
            self.optimiser_failures.labels(model=model, endpoint=endpoint).inc()

    def exposition(self) -> bytes:
        """The metrics in Prometheus text format."""
        return generate_latest(self.registry)
