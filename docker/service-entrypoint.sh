#!/bin/sh
# Entry point of the service image: seed the model volume, then run the command (CMD).
#
# The image carries the bundle set its builder stage trained from simulator data
# (scripts/build_image_bundle.sh) in BUCKETFILL_SEED_MODELS (/opt/bucketfill/seed-models).
# When the model directory (BUCKETFILL_SEED_TARGET, default /models: the volume) holds no bundle
# set yet, i.e. no <name>/<version>/manifest.json, that bundle set is copied into it, so the first
# `docker compose up` serves a working model. A model directory that already holds a bundle set
# is never touched (bundles you trained and copied there, or a newer version, stay as they are).
set -eu

seed=${BUCKETFILL_SEED_MODELS:-/opt/bucketfill/seed-models}
target=${BUCKETFILL_SEED_TARGET:-/models}

has_bundle() {
  for manifest in "$1"/*/*/manifest.json; do
    [ -f "$manifest" ] && return 0
  done
  return 1
}

if [ -d "$target" ] && ! has_bundle "$target"; then
  if has_bundle "$seed"; then
    if cp -R "$seed"/. "$target"/ 2>/dev/null; then
      echo "bucketfill: seeded $target with the image's bundle set from $seed" >&2
    else
      echo "bucketfill: warning: $target holds no bundle set and is not writable; the service" \
           "will not become ready until a bundle set is put there" >&2
    fi
  else
    echo "bucketfill: warning: $target holds no bundle set and the image has none" \
         "in $seed" >&2
  fi
fi

exec "$@"
