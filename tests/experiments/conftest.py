"""Fixtures of the experiment tests: ``bucketfill experiment all`` run once per session with tiny
sizes (40 simulator trials, 30 fill points, 60 soil points, 2 episodes per target and
controller), whose report folders the tests then read."""

from __future__ import annotations

from pathlib import Path

import pytest

from bucketfill.cli import main

SUITE_ARGS = ["--trials", "40", "--fill-points", "30", "--soil-points", "60",
              "--episodes", "2", "--samples", "16", "--fill-sizes", "10,25",
              "--soil-sizes", "20,50", "--hetero-repeats", "3", "--replays", "3",
              "--bootstrap", "200", "--seed", "3", "--no-progress"]
EPISODES = 2  # tests read it as a literal too


@pytest.fixture(scope="session")
def suite_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report folder of one tiny ``bucketfill experiment all`` run."""
    out = tmp_path_factory.getbasetemp() / "experiment-suite"
    code = main(["experiment", "all", "--out", str(out), *SUITE_ARGS])
    assert code == 0
    return out
