#!/usr/bin/env bash
# Build the two deployment images from the repository's Dockerfiles, unchanged:
#
#   scripts/build_images.sh [OPTIONS]
#
#   docker/service.Dockerfile (target `service`)  ->  $BUCKETFILL_SERVICE_IMAGE
#   docker/edge.Dockerfile                         ->  $BUCKETFILL_EDGE_IMAGE
#
# The engine (--engine, env BUCKETFILL_ENGINE; default auto):
#   docker   `docker build`; auto picks it when a Docker engine answers (`docker info`).
#   buildah  `buildah bud --isolation chroot --layers=false --format docker` (Debian's
#            buildah, no daemon; scripts/setup.sh installs it; the Docker image format keeps
#            the service's HEALTHCHECK, which the OCI format drops); auto picks it when no
#            Docker engine answers.
#            Its RUN steps see three host files, mounted read-only, so that a machine whose
#            package registries sit behind a proxy can build (a Docker engine uses its own
#            network settings instead):
#              - the host's CA bundle (BUILD_CA_BUNDLE, default /etc/ssl/certs/ca-certificates.crt)
#                over the image's;
#              - a pip configuration that trusts it and, when WHEELS_DIR holds wheels
#                (default /opt/wheels where it exists), looks there first: with the CPU torch
#                wheel torch-$TORCH_VERSION+cpu there, TORCH_INDEX_URL defaults to PyPI and
#                pip takes that local wheel (its local version sorts above PyPI's CUDA build);
#              - WHEELS_DIR itself.
#
# The base image (--base, env BUCKETFILL_BASE; default auto), the Dockerfiles' PYTHON_IMAGE:
#   pull       pull python:3.11-slim-bookworm from its registry (fails where none is reachable);
#   bootstrap  a stand-in built from Debian's packages (mmdebstrap: bookworm minbase, Debian's
#              Python 3.11 with pip and venv, CA certificates, libgl1, libglib2.0-0), tagged
#              localhost/python:3.11-slim-bookworm. It is cached: the image carries its
#              recipe's digest (label org.bucketfill.base-recipe) and is rebuilt only when the
#              recipe changes; the root file system tarball is kept in BUCKETFILL_CACHE
#              (default /var/cache/bucketfill as root, else ~/.cache/bucketfill), so a removed
#              image is re-imported without downloading again;
#   auto       pull, and bootstrap when the pull fails.
#   A PYTHON_IMAGE set in the environment or with --build-arg is used as it is (no pull, no
#   bootstrap by this script; the engine fetches it if it has to).
#
# Build arguments: taken from the environment when set there (the names .env.example and the
# compose file use) or given with --build-arg NAME=VALUE (which wins); unset ones keep the
# Dockerfiles' defaults. Only these are accepted:
#   PYTHON_IMAGE        both   base image (default python:3.11-slim-bookworm)
#   TORCH_VERSION       service  CPU torch release (2.13.0)
#   TORCH_INDEX_URL     service  index of that torch (https://download.pytorch.org/whl/cpu)
#   BUNDLE_TRIALS       service  simulated trials of the seed bundle (250)
#   BUNDLE_FILL_POINTS  service  fill-model training points (200)
#   BUNDLE_SOIL_POINTS  service  training points of each soil model (500)
#   BUNDLE_SEED         service  seed of the trials and the training (0)
# The defaults make the image that `docker compose build` makes; smaller BUNDLE_* sizes make a
# quicker build whose seed bundle is a rougher model (the deployment test uses them).
#
# Options:
#   --engine auto|docker|buildah     --base auto|pull|bootstrap
#   --only service|edge              build one of the two images
#   --parallel                       build both at once (each log printed whole at the end);
#                                    quicker on a machine with a core to spare
#   --build-arg NAME=VALUE           repeatable, see above
#   --service-tag TAG / --edge-tag TAG   (env BUCKETFILL_SERVICE_IMAGE / BUCKETFILL_EDGE_IMAGE;
#                                         defaults bucketfill-service:latest, bucketfill-edge:latest)
#   -h, --help
# Each build's wall time and the image's size are printed at the end. Exit status: 0 built,
# 2 bad usage or a missing tool (one line on stderr), else the failing build's (1 with
# --parallel).
set -euo pipefail

here=$(cd "$(dirname "$0")/.." && pwd)
cd "$here"

die() { echo "error: $*" >&2; exit 2; }
say() { echo "[build_images] $*" >&2; }

usage() { sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; }

KNOWN_ARGS=(PYTHON_IMAGE TORCH_VERSION TORCH_INDEX_URL BUNDLE_TRIALS BUNDLE_FILL_POINTS
            BUNDLE_SOIL_POINTS BUNDLE_SEED)
DEFAULT_BASE=python:3.11-slim-bookworm
BOOTSTRAP_TAG=localhost/python:3.11-slim-bookworm
RECIPE_LABEL=org.bucketfill.base-recipe

engine=${BUCKETFILL_ENGINE:-auto}
base_mode=${BUCKETFILL_BASE:-auto}
only=""
parallel=0
service_tag=${BUCKETFILL_SERVICE_IMAGE:-bucketfill-service:latest}
edge_tag=${BUCKETFILL_EDGE_IMAGE:-bucketfill-edge:latest}
declare -A args=()
for name in "${KNOWN_ARGS[@]}"; do
  if [ -n "${!name:-}" ]; then args[$name]=${!name}; fi
done

known_arg() {
  local n
  for n in "${KNOWN_ARGS[@]}"; do [ "$n" = "$1" ] && return 0; done
  return 1
}

while [ "$#" -gt 0 ]; do
  case $1 in
    --engine) [ "$#" -ge 2 ] || die "--engine needs a value (auto|docker|buildah)"
              engine=$2; shift 2 ;;
    --base) [ "$#" -ge 2 ] || die "--base needs a value (auto|pull|bootstrap)"
            base_mode=$2; shift 2 ;;
    --only) [ "$#" -ge 2 ] || die "--only needs a value (service|edge)"
            only=$2; shift 2 ;;
    --parallel) parallel=1; shift ;;
    --service-tag) [ "$#" -ge 2 ] && [ -n "$2" ] || die "--service-tag needs a tag"
                   service_tag=$2; shift 2 ;;
    --edge-tag) [ "$#" -ge 2 ] && [ -n "$2" ] || die "--edge-tag needs a tag"
                edge_tag=$2; shift 2 ;;
    --build-arg)
      [ "$#" -ge 2 ] || die "--build-arg needs NAME=VALUE"
      case $2 in *=*) ;; *) die "--build-arg must be NAME=VALUE, got '$2'" ;; esac
      known_arg "${2%%=*}" || die "unknown build argument '${2%%=*}' (known: ${KNOWN_ARGS[*]})"
      args[${2%%=*}]=${2#*=}; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) die "unknown option '$1' (see --help)" ;;
  esac
done

case $engine in auto|docker|buildah) ;; *) die "--engine must be auto, docker or buildah, got '$engine'" ;; esac
case $base_mode in auto|pull|bootstrap) ;; *) die "--base must be auto, pull or bootstrap, got '$base_mode'" ;; esac
case $only in ''|service|edge) ;; *) die "--only must be service or edge, got '$only'" ;; esac
for n in BUNDLE_TRIALS BUNDLE_FILL_POINTS BUNDLE_SOIL_POINTS BUNDLE_SEED; do
  if [ -n "${args[$n]+set}" ]; then
    case ${args[$n]} in
      ''|*[!0-9]*) die "$n must be a non-negative integer, got '${args[$n]}'" ;;
    esac
  fi
done
if [ -n "${args[BUNDLE_TRIALS]+set}" ] && [ "${args[BUNDLE_TRIALS]}" -lt 4 ]; then
  die "BUNDLE_TRIALS must be at least 4 (training needs 4 trials), got ${args[BUNDLE_TRIALS]}"
fi
for n in "${!args[@]}"; do
  [ -n "${args[$n]}" ] || die "build argument $n is empty"
done

# ------------------------------------------------------------------------- the engine
if [ "$engine" = auto ]; then
  if command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1; then
    engine=docker
  elif command -v buildah >/dev/null 2>&1; then
    engine=buildah
  else
    die "no container engine: neither a Docker engine answers (docker info) nor is buildah" \
        "installed (scripts/setup.sh installs buildah on Debian)"
  fi
elif [ "$engine" = docker ]; then
  command -v docker >/dev/null 2>&1 || die "--engine docker: docker is not installed"
  docker info >/dev/null 2>&1 || die "--engine docker: no Docker engine answers (docker info)"
else
  command -v buildah >/dev/null 2>&1 \
    || die "--engine buildah: buildah is not installed (scripts/setup.sh installs it)"
fi
say "engine: $engine"

image_exists() {
  if [ "$engine" = docker ]; then docker image inspect "$1" >/dev/null 2>&1
  else buildah inspect --type image "$1" >/dev/null 2>&1; fi
}

image_label() {
  if [ "$engine" = docker ]; then
    docker image inspect --format "{{index .Config.Labels \"$2\"}}" "$1" 2>/dev/null
  else
    buildah inspect --type image --format "{{index .OCIv1.Config.Labels \"$2\"}}" "$1" \
      2>/dev/null
  fi
}

image_size() {
  if [ "$engine" = docker ]; then docker image inspect --format '{{.Size}}' "$1"
  else
    # buildah has no size field; podman (installed beside it) reports the image's size
    if command -v podman >/dev/null 2>&1; then podman image inspect --format '{{.Size}}' "$1"
    else echo "?"; fi
  fi
}

# volumes and pip settings of buildah's RUN steps (see the header)
work=$(mktemp -d "${TMPDIR:-/tmp}/bucketfill-images.XXXXXX")
trap 'rm -rf "$work"' EXIT
buildah_mounts=()
if [ "$engine" = buildah ]; then
  ca=${BUILD_CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}
  wheels=${WHEELS_DIR-/opt/wheels}
  printf '[global]\n' > "$work/pip.conf"
  if [ -n "$ca" ]; then
    [ -f "$ca" ] || die "BUILD_CA_BUNDLE $ca is not a file"
    buildah_mounts+=(-v "$ca:/etc/ssl/certs/ca-certificates.crt:ro")
    printf 'cert = /etc/ssl/certs/ca-certificates.crt\n' >> "$work/pip.conf"
  fi
  if [ -n "$wheels" ] && [ -d "$wheels" ]; then
    buildah_mounts+=(-v "$wheels:/opt/bucketfill-wheels:ro")
    printf 'find-links = /opt/bucketfill-wheels\n' >> "$work/pip.conf"
    torch_version=${args[TORCH_VERSION]:-2.13.0}
    if [ -z "${args[TORCH_INDEX_URL]+set}" ] \
        && compgen -G "$wheels/torch-${torch_version}+cpu-*.whl" >/dev/null; then
      args[TORCH_INDEX_URL]=https://pypi.org/simple
      say "torch: the local wheel $(basename "$(compgen -G "$wheels/torch-${torch_version}+cpu-*.whl" | head -1)")"
    fi
  elif [ -n "${WHEELS_DIR:-}" ]; then
    die "WHEELS_DIR $WHEELS_DIR is not a directory"
  fi
  buildah_mounts+=(-v "$work/pip.conf:/etc/pip.conf:ro")
fi

build() {  # build CONTEXT DOCKERFILE TAG [extra engine arguments...]
  local ctx=$1 file=$2 tag=$3
  shift 3
  if [ "$engine" = docker ]; then
    docker build -f "$file" -t "$tag" "$@" "$ctx"
  else
    buildah bud --isolation chroot --layers=false --format docker "${buildah_mounts[@]}" \
      -f "$file" -t "$tag" "$@" "$ctx"
  fi
}

# ------------------------------------------------------------------------- the base image
bootstrap_recipe() {
  # everything that decides the bootstrapped base; its digest names the cache
  cat <<'EOF'
suite: bookworm
variant: minbase
include: python3,python3-venv,python3-pip,ca-certificates,libgl1,libglib2.0-0
FROM scratch
ADD rootfs.tar /
RUN rm -f /usr/lib/python3.11/EXTERNALLY-MANAGED \
    && ln -sf /usr/bin/python3 /usr/local/bin/python && ln -sf /usr/bin/pip3 /usr/local/bin/pip
ENV LANG=C.UTF-8
CMD ["python3"]
EOF
}

bootstrap_base() {
  local recipe digest cache tarball ctx
  recipe=$(bootstrap_recipe)
  digest=$(printf '%s' "$recipe" | sha256sum | cut -c1-16)
  if image_exists "$BOOTSTRAP_TAG" && [ "$(image_label "$BOOTSTRAP_TAG" "$RECIPE_LABEL")" = "$digest" ]; then
    say "base: cached $BOOTSTRAP_TAG (recipe $digest)"
    return 0
  fi
  if [ "$(id -u)" -eq 0 ]; then cache=${BUCKETFILL_CACHE:-/var/cache/bucketfill}
  else cache=${BUCKETFILL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/bucketfill}; fi
  mkdir -p "$cache"
  tarball=$cache/base-rootfs-$digest.tar
  if [ ! -s "$tarball" ]; then
    command -v mmdebstrap >/dev/null 2>&1 \
      || die "--base bootstrap needs mmdebstrap (scripts/setup.sh installs it on Debian)"
    say "base: bootstrapping Debian bookworm with mmdebstrap (recipe $digest)"
    local include
    include=$(sed -n 's/^include: //p' <<<"$recipe")
    # --format=tar: the name's .part suffix would make mmdebstrap's automatic choice a directory
    mmdebstrap --quiet --format=tar --variant=minbase --include="$include" bookworm \
      "$tarball.part"
    mv "$tarball.part" "$tarball"
    # older recipes' tarballs are of no further use
    find "$cache" -maxdepth 1 -name 'base-rootfs-*.tar' ! -name "base-rootfs-$digest.tar" \
      -delete
  else
    say "base: root file system from the cache $tarball"
  fi
  ctx=$work/base
  mkdir -p "$ctx"
  ln "$tarball" "$ctx/rootfs.tar" 2>/dev/null || cp "$tarball" "$ctx/rootfs.tar"
  sed -n '/^FROM /,$p' <<<"$recipe" > "$ctx/Containerfile"
  if [ "$engine" = docker ]; then
    docker build -f "$ctx/Containerfile" -t "$BOOTSTRAP_TAG" --label "$RECIPE_LABEL=$digest" \
      "$ctx" >&2
  else
    buildah bud --isolation chroot --layers=false --format docker -f "$ctx/Containerfile" \
      -t "$BOOTSTRAP_TAG" --label "$RECIPE_LABEL=$digest" "$ctx" >&2
  fi
  rm -f "$ctx/rootfs.tar"
  say "base: built $BOOTSTRAP_TAG (recipe $digest)"
}

pull_base() {
  if [ "$engine" = docker ]; then docker pull --quiet "$DEFAULT_BASE" >&2
  else
    # fully qualified: buildah may refuse a short name where no search registry is set
    buildah pull --quiet "docker.io/library/$DEFAULT_BASE" >&2 \
      && args[PYTHON_IMAGE]=docker.io/library/$DEFAULT_BASE
  fi
}

if [ -n "${args[PYTHON_IMAGE]+set}" ]; then
  say "base: ${args[PYTHON_IMAGE]} as given"
else
  case $base_mode in
    pull) pull_base || die "--base pull: could not pull $DEFAULT_BASE" ;;
    bootstrap) bootstrap_base; args[PYTHON_IMAGE]=$BOOTSTRAP_TAG ;;
    auto)
      if pull_base 2>"$work/pull.err"; then
        say "base: pulled $DEFAULT_BASE"
      else
        say "base: no registry answered ($(tail -1 "$work/pull.err" | cut -c1-160));" \
            "bootstrapping instead"
        bootstrap_base
        args[PYTHON_IMAGE]=$BOOTSTRAP_TAG
      fi ;;
  esac
fi

# ------------------------------------------------------------------------- the images
build_args=()
edge_args=()
for n in "${!args[@]}"; do
  build_args+=(--build-arg "$n=${args[$n]}")
  [ "$n" = PYTHON_IMAGE ] && edge_args+=(--build-arg "$n=${args[$n]}")
done

timed_build() {  # timed_build NAME DOCKERFILE TAG [engine arguments...]: the report line
  local name=$1 file=$2 tag=$3 t0 t1 size
  shift 3
  say "$name: building $tag from $file"
  t0=$(date +%s)
  build . "$file" "$tag" "$@" || return
  t1=$(date +%s)
  size=$(image_size "$tag")
  if [ "$size" != "?" ]; then size=$(awk -v b="$size" 'BEGIN { printf "%.2f GB", b / 1e9 }'); fi
  echo "$name $tag: built in $((t1 - t0)) s, $size" > "$work/$name.report"
}

names=()
[ "$only" != edge ] && names+=(service)
[ "$only" != service ] && names+=(edge)
run_one() {
  case $1 in
    service) timed_build service docker/service.Dockerfile "$service_tag" --target service \
               "${build_args[@]}" ;;
    edge) timed_build edge docker/edge.Dockerfile "$edge_tag" "${edge_args[@]}" ;;
  esac
}

t_all=$(date +%s)
if [ "$parallel" = 1 ] && [ ${#names[@]} -gt 1 ]; then
  # both at once: much of a build waits on one core (unpacking, committing, deleting its
  # working container) or on the network; each log is printed whole once both are done
  declare -A pids=()
  for name in "${names[@]}"; do
    run_one "$name" > "$work/$name.log" 2>&1 &
    pids[$name]=$!
  done
  failed=""
  for name in "${names[@]}"; do
    if ! wait "${pids[$name]}"; then failed="$failed $name"; fi
  done
  for name in "${names[@]}"; do
    echo "----- $name build log" >&2
    cat "$work/$name.log" >&2
  done
  [ -z "$failed" ] || { echo "error: the build of${failed} failed (its log is above)" >&2; exit 1; }
else
  for name in "${names[@]}"; do run_one "$name"; done
fi
for name in "${names[@]}"; do say "$(cat "$work/$name.report")"; done
say "all built in $(( $(date +%s) - t_all )) s"
