"""Fixtures and hooks of the whole suite.

``scripts/test.sh`` runs the suite on two pytest-xdist workers (``--dist loadscope``: a module's
tests stay on one worker, so its module-scoped fixtures are made once). Two things make that
quicker than one process and keep it exact:

- ``shared_build``: a folder under the session's base temporary directory that every worker
  of the run sees, held under an exclusive file lock while it is built. The expensive session
  fixtures (the trained bundle sets, the tiny experiment run) are built there once per test
  session, not once per worker; a worker that needs one while another builds it waits for it.
  Without xdist it is the plain base temporary directory.
- the collection order: the modules listed in ``FIRST`` are moved to the front, so that the
  longest modules (the compose stack: image builds that mostly wait on disk and on one core;
  the schemathesis runs) start at once, one per worker, and the short ones fill in after.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path

import pytest

# The service's decision processes (``model_processes``, default 1) would start a fork server
# and a child, which loads the bundle set, for every app and server the suite starts, though
# its requests come one at a time; the tests of that feature ask for it
# (tests/service/test_service_offload.py), everything else runs without.
os.environ.setdefault("BUCKETFILL_MODEL_PROCESSES", "0")

FIRST = ("tests/deploy/test_compose_stack.py", "tests/contract/test_contract_openapi.py")
"""Modules run first (by path from the repository root), longest first: the compose stack
(~9 min, its image builds), then the three schemathesis runs against one served bundle (~4
min). Each then starts at once on a worker of its own."""


def shared_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The base temporary directory of this test session, the same for every xdist worker (a
    worker's own base directory is a ``popen-gwN`` folder inside the session's)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f"{path.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield path
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def shared_build(
    tmp_path_factory: pytest.TempPathFactory,
) -> Callable[[str], AbstractContextManager[Path]]:
    """``with shared_build(name) as folder:`` the session's folder ``name``, shared by all
    workers, locked for the body (which must build what is missing and keep what is there)."""
    root = shared_root(tmp_path_factory)

    def build(name: str) -> AbstractContextManager[Path]:
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"a shared folder's name must be a plain name, got {name!r}")
        return _locked(root / name)

    return build


def pytest_configure(config: pytest.Config) -> None:
    """Compile the controller's numba loop once, in the controlling process, before any worker
    starts: a fresh checkout has no numba cache, and every worker, served process and decision
    process would otherwise compile it at once (~20 s each on two busy cores)."""
    if hasattr(config, "workerinput"):  # an xdist worker: the controller has done it
        return
    try:
        from bucketfill.models import compiled
    except ImportError:  # the edge install (no models): nothing to compile
        return
    compiled.warm()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Move the modules of ``FIRST`` to the front, whole and in their own order (a module's
    tests stay together, so its module-scoped fixtures are made once)."""
    rank = {name: i for i, name in enumerate(FIRST)}
    root = config.rootpath

    def key(item: pytest.Item) -> int:
        try:
            rel = item.path.relative_to(root).as_posix()
        except ValueError:
            return len(FIRST)
        return rank.get(rel, len(FIRST))

    items.sort(key=key)  # stable: the other modules keep their collection order
