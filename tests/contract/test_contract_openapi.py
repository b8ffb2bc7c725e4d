"""Schemathesis against the service's own OpenAPI document: every operation, positive and
negative generated requests (at least 1000 in all), no 5xx, every response conforming to the
status codes, content types and schemas the document declares."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.generation.modes import GenerationMode
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
)

from bucketfill.service.app import create_app
from bucketfill.service.settings import ServiceSettings

pytestmark = pytest.mark.slow

# generated requests per operation and generation mode (11 operations; bodies get more)
EXAMPLES = {"body": 180, "path": 40, "plain": 3}
MIN_TOTAL = 1000

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]


def _fuzz(operation: Any, mode: GenerationMode, n: int, seen_ok: set[str]) -> int:
    """Send ``n`` generated requests to ``operation`` and check each answer; return the count."""
    checks = [*CHECKS, negative_data_rejection] if mode.is_negative else CHECKS
    calls = 0

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(
        max_examples=n,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(HealthCheck),
    )
    def run(case: schemathesis.Case) -> None:
        nonlocal calls
        response = case.call()
        calls += 1
        if response.status_code < 300:
            seen_ok.add(operation.label)
        case.validate_response(response, checks=checks)

    run()
    return calls


def test_generated_requests_get_no_5xx_and_conforming_responses(contract_bundle_root: Path):
    # cheap limits keep valid decide-transition requests fast; the checks are the same
    app = create_app(
        ServiceSettings(
            model_dir=contract_bundle_root,
            load_in_background=False,
            max_samples=8,
            max_drag_options=4,
            max_batch=16,
        )
    )
    app.state.registry.load_all()
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    total = 0
    seen_ok: set[str] = set()
    for result in schema.get_all_operations():
        operation = result.ok()
        has_body = bool(operation.body)
        has_path = bool(operation.path_parameters)
        n = EXAMPLES["body" if has_body else "path" if has_path else "plain"]
        total += _fuzz(operation, GenerationMode.POSITIVE, n, seen_ok)
        if has_body:  # (a free-form path string has no schema-violating values)
            total += _fuzz(operation, GenerationMode.NEGATIVE, n, seen_ok)
    assert total >= MIN_TOTAL, f"only {total} generated requests"
    # the positive requests get past validation somewhere, not only errors
    assert {"GET /healthz", "GET /metrics", "GET /v1/models"} <= seen_ok
