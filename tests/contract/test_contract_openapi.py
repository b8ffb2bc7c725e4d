"""Schemathesis against the running service and its own OpenAPI document, the way a user runs it
(``schemathesis run URL/openapi.json --checks all``): every phase (examples, coverage, fuzzing,
stateful), every check on, positive-data acceptance included (a request the document allows must
not get a 4xx that says it is invalid), negative-data rejection (a request the document forbids
must be refused), no 5xx, every response conforming to the document.

Three runs: schemathesis's own seed (drawn per run; a failure message names it, rerun with
``--seed``) and the fixed seeds 1 and 2. The service runs with small request limits so that the
valid decide-transition requests the fuzzer generates stay quick; the document states the limits
it runs with, so the checks are the same."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from service_fixtures import served

pytestmark = pytest.mark.slow

LIMITS = {
    "BUCKETFILL_MAX_SAMPLES": "8",
    "BUCKETFILL_MAX_DRAG_OPTIONS": "4",
    "BUCKETFILL_MAX_BATCH": "16",
}
# at most 40 generated requests per operation and phase (schemathesis's default is 100: this
# keeps each run under a minute or so; the three runs give some 3700 requests)
MAX_EXAMPLES = 40
MIN_GENERATED = 1000
MODEL_OPERATIONS = ("POST /v1/predict", "POST /v1/optimise-scoop", "POST /v1/decide-transition")


SERVER_LOG: list[Path] = []


@pytest.fixture(scope="module")
def service_url(contract_bundle_root: Path, tmp_path_factory: pytest.TempPathFactory
                ) -> Iterator[str]:
    log = tmp_path_factory.mktemp("contract-server") / "serve.log"
    SERVER_LOG[:] = [log]
    with served(contract_bundle_root, env=LIMITS, log_path=log) as (url, _proc):
        yield url


def _server_log_tail(lines: int = 40) -> str:
    """The served process's last log lines (a failure's other side)."""
    if not SERVER_LOG or not SERVER_LOG[0].is_file():
        return ""
    tail = SERVER_LOG[0].read_text(errors="replace").splitlines()[-lines:]
    return "\n--- server log ---\n" + "\n".join(line[:300] for line in tail)


def _run(url: str, seed: int | None, out: Path) -> tuple[dict[str, Any], str]:
    """``schemathesis run`` with every check; its JSON report and its console output."""
    cmd = [sys.executable, "-m", "schemathesis.cli", "run", f"{url}/openapi.json",
           "--checks", "all", "--max-examples", str(MAX_EXAMPLES), "--workers", "1",
           "--no-color", "--report", "json",
           "--report-json-path", str(out)]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    # in the test's own folder: schemathesis keeps its example database under the working one
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=out.parent)
    console = proc.stdout + proc.stderr
    assert out.is_file(), console[-3000:]
    return json.loads(out.read_text()), console


def _findings(console: str) -> str:
    """What schemathesis found, in short: each failure's operation, check, status and answer,
    and the seed it ran with (the full requests are in its console output)."""
    keep = []
    lines = console.splitlines()
    for line in lines:
        text = line.strip()
        if (text.startswith(("___", "- ", "[", "Seed:")) or text.startswith("`{")
                or "Test Case ID" in text):
            keep.append(text[:400])
    if len(keep) <= 2:  # a failure this filter does not know: its whole report
        start = next((i for i, line in enumerate(lines)
                      if "FAILURES" in line or "ERRORS" in line), 0)
        keep = [line[:400] for line in lines[start:start + 80]]
    return "\n".join(keep)


@pytest.mark.parametrize("seed", [None, 1, 2], ids=["schemathesis-seed", "seed-1", "seed-2"])
def test_schemathesis_with_every_check_finds_nothing(service_url: str, tmp_path: Path,
                                                     seed: int | None) -> None:
    report, console = _run(service_url, seed, tmp_path / "report.json")
    found = _findings(console)
    assert report["exit_code"] == 0, (found or console[-3000:]) + _server_log_tail()
    assert report["failures"] == [], found
    assert report["errors"] == [], console[-3000:]
    assert report["complete"] and report["stop_reason"] == "completed"
    assert seed is None or report["seed"] == seed
    assert report["operations"]["tested"] == report["operations"]["selected"] == 11
    assert all(p["status"] == "success" for p in report["phases"].values()), report["phases"]
    assert report["test_cases"]["generated"] >= MIN_GENERATED
    assert report["test_cases"]["with_failures"] == 0
    # nothing of the document that schemathesis could not use (unresolvable references,
    # regular expressions it cannot generate from, generated data it judged mostly invalid)
    assert {k: v for k, v in report["warnings"].items() if v} == {}
    # valid requests got through to the models, in every phase that generates them
    for operation in MODEL_OPERATIONS:
        rates = report["valid_rates"][operation]
        assert rates["coverage"]["accepted"] > 0 and rates["fuzzing"]["accepted"] > 0, rates
