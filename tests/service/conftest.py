"""Fixtures of the service tests: a real bundle set trained on simulator data, and clients."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_fixtures import NAME, VERSION, build_bundle_root

from bucketfill.models.bundleset import ControllerBundle
from bucketfill.service.app import create_app
from bucketfill.service.settings import ServiceSettings

SharedBuild = Callable[[str], AbstractContextManager[Path]]


@pytest.fixture(scope="session")
def bundle_root(shared_build: SharedBuild) -> Path:
    """The session's bundle root, NAME/VERSION trained once for all workers (do not modify
    it)."""
    with shared_build("service-bundle") as base:
        return build_bundle_root(base)


@pytest.fixture(scope="session")
def bundle(bundle_root: Path) -> ControllerBundle:
    """The trained bundle set, loaded directly (the reference the service is compared with)."""
    return ControllerBundle.load(bundle_root / NAME / VERSION)


@pytest.fixture(scope="session")
def seed_bundle_root(shared_build: SharedBuild) -> Path:
    """A bundle root whose NAME/VERSION was trained with ``fill_inputs="seed"`` (the fill model
    reads the soil state and the action only) on the same trials (do not modify it)."""
    with shared_build("service-bundle") as base:
        return build_bundle_root(base, "seed")


@pytest.fixture(scope="session")
def seed_bundle(seed_bundle_root: Path) -> ControllerBundle:
    return ControllerBundle.load(seed_bundle_root / NAME / VERSION)


@pytest.fixture()
def model_dir(tmp_path: Path, bundle_root: Path) -> Path:
    """A private copy of the bundle root that a test may change."""
    target = tmp_path / "models"
    shutil.copytree(bundle_root, target)
    return target


@pytest.fixture(scope="module")
def client(bundle_root: Path) -> Iterator[TestClient]:
    """A client of an app serving the session's bundle root (auth off)."""
    settings = ServiceSettings(model_dir=bundle_root, load_in_background=False)
    with TestClient(create_app(settings)) as test_client:
        yield test_client


@pytest.fixture()
def app_client(bundle_root: Path, request: pytest.FixtureRequest) -> Iterator[TestClient]:
    """A client of an app serving the session's bundle root with the settings overrides of the
    test's ``indirect`` parameter (a dict of ServiceSettings fields; none: the defaults)."""
    overrides = getattr(request, "param", {})
    settings = ServiceSettings(model_dir=bundle_root, load_in_background=False, **overrides)
    with TestClient(create_app(settings)) as test_client:
        yield test_client


@pytest.fixture(scope="module")
def seed_client(seed_bundle_root: Path) -> Iterator[TestClient]:
    """A client of an app serving the ``"seed"`` bundle root (auth off)."""
    settings = ServiceSettings(model_dir=seed_bundle_root, load_in_background=False)
    with TestClient(create_app(settings)) as test_client:
        yield test_client
