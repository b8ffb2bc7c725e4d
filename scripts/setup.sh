#!/usr/bin/env bash
# One-time set-up on a fresh machine (Debian/Ubuntu, Python >= 3.11):
#   - system packages the tests use: libusb-1.0-0 (pyrealsense2 loads it), docker-compose
#     (validates the compose file without a Docker engine) and postgresql (the central trial
#     store's tests start a throwaway server from its binaries);
#   - the container tools of the deployment test (Debian, as root; skipped with a note
#     elsewhere or with BUCKETFILL_NO_CONTAINER_TOOLS=1): buildah, podman, mmdebstrap, runc,
#     and the settings they need on this kind of machine (install_container_tools below);
#     podman-compose comes with the dev extra;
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

# ---------------------------------------------------------------- container tools
# Debian's buildah, podman, mmdebstrap and runc build and run the images without a Docker engine
# (scripts/build_images.sh, tests/deploy/test_compose_stack.py). Settings, written only where
# the file is absent or was written by this script (a file of someone else's is left alone):
#   /etc/containers/storage.conf     driver overlay where the kernel mounts overlay on the
#                                    storage's file system, else vfs (copies every layer);
#   /etc/containers/containers.conf  no default ulimits (raising RLIMIT_NPROC/NOFILE is refused
#                                    in this kind of sandbox), runc (crun fails on its hybrid
#                                    cgroup layout), cgroupfs, events to a file (no journald).
MARK="# written by bucketfill scripts/setup.sh (re-run it to refresh; delete this line to keep"
MARK="$MARK your own edits)"
ours_or_absent() { [ ! -e "$1" ] || head -1 "$1" | grep -qF "$MARK"; }

storage_driver() {
  # the driver of a storage configured by this script stays (switching orphans its images)
  if [ -f /etc/containers/storage.conf ] && ours_or_absent /etc/containers/storage.conf; then
    sed -n 's/^driver = "\(.*\)"/\1/p' /etc/containers/storage.conf
    return
  fi
  local graph=/var/lib/containers/storage probe
  mkdir -p "$graph"
  probe=$(mktemp -d "$graph/.overlay-probe.XXXXXX")
  mkdir -p "$probe"/lower "$probe"/upper "$probe"/work "$probe"/merged
  if mount -t overlay overlay \
      -o "lowerdir=$probe/lower,upperdir=$probe/upper,workdir=$probe/work" "$probe/merged" \
      2>/dev/null; then
    umount "$probe/merged"
    echo overlay
  else
    echo vfs
  fi
  rm -rf "$probe"
}

install_container_tools() {
  if [ -n "${BUCKETFILL_NO_CONTAINER_TOOLS:-}" ]; then
    echo "container tools: skipped (BUCKETFILL_NO_CONTAINER_TOOLS is set)" >&2
    return 0
  fi
  if [ ! -f /etc/debian_version ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "container tools: skipped (not Debian); install buildah, podman, mmdebstrap and" \
         "runc yourself to build the images and run the deployment test" >&2
    return 0
  fi
  if [ "$(id -u)" -ne 0 ]; then
    echo "container tools: skipped (not root); for the images and the deployment test:" \
         "sudo apt-get install -y buildah podman mmdebstrap runc, then re-run this as root" \
         "for their settings" >&2
    return 0
  fi
  local pkgs=() p driver
  for p in buildah podman mmdebstrap runc; do
    dpkg -s "$p" >/dev/null 2>&1 || pkgs+=("$p")
  done
  if [ ${#pkgs[@]} -gt 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${pkgs[@]}" >/dev/null
  fi
  mkdir -p /etc/containers
  driver=$(storage_driver)
  if ours_or_absent /etc/containers/storage.conf; then
    printf '%s\n' "$MARK" '[storage]' "driver = \"$driver\"" \
      'runroot = "/run/containers/storage"' 'graphroot = "/var/lib/containers/storage"' \
      > /etc/containers/storage.conf
  else
    echo "container tools: /etc/containers/storage.conf is not this script's, left as it is" >&2
  fi
  if ours_or_absent /etc/containers/containers.conf; then
    printf '%s\n' "$MARK" '[containers]' 'default_ulimits = []' '' '[engine]' \
      'runtime = "runc"' 'cgroup_manager = "cgroupfs"' 'events_logger = "file"' \
      > /etc/containers/containers.conf
  else
    echo "container tools: /etc/containers/containers.conf is not this script's, left as" \
         "it is" >&2
  fi
  echo "container tools: buildah, podman, mmdebstrap, runc ready (storage driver $driver)" >&2
}

install_container_tools

PY=${PYTHON:-python3}
[ -d .venv ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install --quiet torch==2.13.0
python -m pip install --quiet -e ".[full,dev,robot,camera]"
echo "set-up done: . .venv/bin/activate"
