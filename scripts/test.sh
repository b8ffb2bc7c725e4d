#!/usr/bin/env bash
# The test command: lint, type-check, then the whole test suite (slow end-to-end tests included).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${VIRTUAL_ENV:-}" ] && [ -d .venv ]; then . .venv/bin/activate; fi
ruff check .
mypy
exec python -m pytest "$@"
