#!/usr/bin/env bash
# One-time set-up on a fresh machine: a virtual environment in .venv with the pinned CPU torch
# first (any other torch request would pull a multi-GB CUDA build), then the project with its
# development extras. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -d .venv ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet torch==2.13.0
python -m pip install --quiet -e ".[dev]"
echo "set-up done: . .venv/bin/activate"
