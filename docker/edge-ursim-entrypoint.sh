#!/bin/sh
# Entry point of the edge client in the compose `ursim` profile: bring the URSim controller to
# RUNNING through its dashboard (wait for port 29999, `power on`, poll `robotmode` until IDLE,
# `brake release`, poll until RUNNING; bucketfill.client.backends.ursim_startup), then run the
# command (the trial: `bucketfill-edge run --robot ur10e ...`).
#   URSIM_HOST (127.0.0.1: the edge container shares the URSim container's network namespace)
#   URSIM_DASHBOARD_PORT (29999)  URSIM_BOOT_TIMEOUT (300 s)  URSIM_MODE_TIMEOUT (60 s)
set -eu

python -m bucketfill.client.backends.ursim_startup \
  --host "${URSIM_HOST:-127.0.0.1}" \
  --port "${URSIM_DASHBOARD_PORT:-29999}" \
  --boot-timeout "${URSIM_BOOT_TIMEOUT:-300}" \
  --mode-timeout "${URSIM_MODE_TIMEOUT:-60}"

exec "$@"
