#!/usr/bin/env bash
# The test command: lint, type-check, then the whole test suite (slow end-to-end tests included).
#
# The suite runs on pytest-xdist workers (BUCKETFILL_TEST_WORKERS, default 3; 0 runs it in this
# one process), a module's tests on one worker (--dist loadscope: module-scoped fixtures made
# once) in collection order (tests/conftest.py puts the longest modules first). Three workers on
# two cores: the compose stack's worker mostly waits on its image builds, so two workers stay
# busy with the rest. Extra arguments go to pytest (e.g. a folder, -k, -x, -n 0).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${VIRTUAL_ENV:-}" ] && [ -d .venv ]; then . .venv/bin/activate; fi
workers=${BUCKETFILL_TEST_WORKERS:-3}
case $workers in
  ''|*[!0-9]*) echo "error: BUCKETFILL_TEST_WORKERS must be a whole number, got '$workers'" >&2
               exit 2 ;;
esac
ruff check .
mypy
exec python -m pytest -n "$workers" --dist loadscope --no-loadscope-reorder "$@"
