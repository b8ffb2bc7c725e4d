"""Fixtures of the experiment tests: ``bucketfill experiment all`` run once per session with tiny
sizes (40 simulator trials, 30 fill points, 60 soil points, 2 episodes per target and
controller), whose report folders the tests then read. It is run once per session, for every
xdist worker (``shared_build``)."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path

import pytest

from bucketfill.cli import main

SUITE_ARGS = ["--trials", "40", "--fill-points", "30", "--soil-points", "60",
              "--episodes", "2", "--samples", "16", "--fill-sizes", "10,25",
              "--soil-sizes", "20,50", "--hetero-repeats", "3", "--replays", "3",
              "--bootstrap", "200", "--seed", "3", "--no-progress"]
EPISODES = 2  # tests read it as a literal too


@pytest.fixture(scope="session")
def suite_out(shared_build: Callable[[str], AbstractContextManager[Path]]) -> Path:
    """The report folder of one tiny ``bucketfill experiment all`` run."""
    with shared_build("experiment-suite") as base:
        out = base / "out"
        done = base / "exit-status"
        if not done.is_file():
            code = main(["experiment", "all", "--out", str(out), *SUITE_ARGS])
            done.write_text(str(code))
        assert done.read_text() == "0", f"bucketfill experiment all exited {done.read_text()}"
    return out
