#!/usr/bin/env bash
# Build the controller bundle set the service image ships, from simulator data:
#
#   scripts/build_image_bundle.sh OUT_ROOT
#
# 1. `bucketfill sim collect` runs random trials in the simulated soil bin into a trial data set;
# 2. `bucketfill train` fits the PCA encoder, the fill model and the soil models on it and writes
#    the bundle set to OUT_ROOT/<name>/<version>/ (the layout `bucketfill serve --model-dir`
#    reads; the newest version is the active one).
#
# Sizes and seed come from the environment (defaults: the demo's sizes):
#   BUNDLE_TRIALS (250)  BUNDLE_FILL_POINTS (200)  BUNDLE_SOIL_POINTS (500)  BUNDLE_SEED (0)
#   BUNDLE_NAME (bucketfill)  BUNDLE_MODEL (vhgpr | homoscedastic)
#   BUNDLE_DATA: keep the trial data set in this folder (default: a temporary folder, removed)
#   BUCKETFILL: the bucketfill command to run (default: bucketfill on PATH)
# The same command runs in the service image's builder stage (docker/service.Dockerfile).
set -euo pipefail

if [ "$#" -ne 1 ] || [ -z "$1" ]; then
  echo "usage: $0 OUT_ROOT  (see the comment at the top for the BUNDLE_* settings)" >&2
  exit 2
fi
out=$1
trials=${BUNDLE_TRIALS:-250}
fill_points=${BUNDLE_FILL_POINTS:-200}
soil_points=${BUNDLE_SOIL_POINTS:-500}
seed=${BUNDLE_SEED:-0}
name=${BUNDLE_NAME:-bucketfill}
model=${BUNDLE_MODEL:-vhgpr}
bf=${BUCKETFILL:-bucketfill}

for pair in "BUNDLE_TRIALS=$trials" "BUNDLE_FILL_POINTS=$fill_points" \
            "BUNDLE_SOIL_POINTS=$soil_points" "BUNDLE_SEED=$seed"; do
  value=${pair#*=}
  case $value in
    ''|*[!0-9]*) echo "error: ${pair%%=*} must be a non-negative integer, got '$value'" >&2
                 exit 2 ;;
  esac
done
if [ "$trials" -lt 4 ]; then
  echo "error: BUNDLE_TRIALS must be at least 4 (training needs 4 trials), got $trials" >&2
  exit 2
fi

if [ -n "${BUNDLE_DATA:-}" ]; then
  data=$BUNDLE_DATA
else
  work=$(mktemp -d "${TMPDIR:-/tmp}/bucketfill-bundle.XXXXXX")
  trap 'rm -rf "$work"' EXIT
  data=$work/trials
fi

echo "[bundle] collecting $trials simulated trials (seed $seed) into $data" >&2
"$bf" sim collect --trials "$trials" --seed "$seed" --out "$data" --no-progress >&2
echo "[bundle] training $model on $fill_points fill / $soil_points soil points into $out" >&2
mkdir -p "$out"
"$bf" train --data "$data" --out "$out" --name "$name" --model "$model" \
  --fill-points "$fill_points" --soil-points "$soil_points" --seed "$seed"
