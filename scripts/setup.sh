#!/usr/bin/env bash
# One-time set-up on a fresh machine (Debian/Ubuntu, Python >= 3.11):
#   - system packages the tests use: libusb-1.0-0 (pyrealsense2 loads it), docker-compose
#     (validates the compose file without a Docker engine) and postgresql (the central trial
#     store's tests start a throwaway server from its binaries);
#   - a virtual environment in .venv with the pinned CPU torch FIRST (any other torch request
#     would pull a multi-GB CUDA build), then the project with the full install (`full`: the
#     models, the service, the experiments), its development and hardware extras (ur-rtde,
#     pyrealsense2: their backends are tested against emulators). The edge client alone needs
#     only `pip install ".[edge]"` (no torch; README, "Set up").
# Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
dpkg -s libusb-1.0-0 >/dev/null 2>&1 || need+=(libusb-1.0-0)
command -v docker-compose >/dev/null 2>&1 || need+=(docker-compose)
compgen -G '/usr/lib/postgresql/*/bin/initdb' >/dev/null || need+=(postgresql)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" -eq 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "please install: sudo apt-get install -y ${need[*]}" >&2
    exit 1
  fi
fi

PY=${PYTHON:-python3}
[ -d .venv ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install --quiet torch==2.13.0
python -m pip install --quiet -e ".[full,dev,robot,camera]"
echo "set-up done: . .venv/bin/activate"
