"""Fixtures of the contract tests: the same real bundle set as the service tests."""

from __future__ import annotations

import sys
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))

from service_fixtures import NAME, VERSION, build_bundle_root

from bucketfill.models.bundleset import ControllerBundle


@pytest.fixture(scope="session")
def contract_bundle_root(shared_build: Callable[[str], AbstractContextManager[Path]]) -> Path:
    """The session's bundle root (shared on disk with the service tests, and by all workers,
    when both run)."""
    with shared_build("service-bundle") as base:
        return build_bundle_root(base)


@pytest.fixture(scope="session")
def contract_bundle(contract_bundle_root: Path) -> ControllerBundle:
    return ControllerBundle.load(contract_bundle_root / NAME / VERSION)
