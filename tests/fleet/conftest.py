"""Fixtures of the central trial store's tests: one real PostgreSQL server for the session (a
throwaway cluster, see ``pgserver``), a fresh database per test, and small edge logs made once
by the simulated rig."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from pgserver import PgServer, server_bindir

from bucketfill.client.cli import main as edge_main


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PgServer]:
    pytest.importorskip("psycopg")
    bindir = server_bindir()
    if bindir is None:
        pytest.skip("no PostgreSQL server binaries (apt-get install postgresql)")
    server = PgServer(bindir)
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def pg_url(pg_server: PgServer) -> str:
    """The URL of a fresh, empty database on the session's server."""
    return pg_server.new_database()


@pytest.fixture(scope="session")
def rig_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Three edge logs of finished trials from the simulated rig (seeds 1, 2, 3; 4, 3 and 3
    trials of at most two drag steps): {rig name: log path}."""
    root = tmp_path_factory.mktemp("rig-logs")
    logs = {}
    for name, seed, n in (("rig-a", 1, 4), ("rig-b", 2, 3), ("rig-c", 3, 3)):
        log = root / f"{name}.sqlite"
        rc = edge_main(["collect", "--trials", str(n), "--seed", str(seed), "--log", str(log),
                        "--max-steps", "2", "--no-progress"])
        assert rc == 0
        logs[name] = log
    return logs
