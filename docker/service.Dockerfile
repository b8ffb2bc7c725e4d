# syntax=docker/dockerfile:1
# The bucketfill model service: `bucketfill serve` (uvicorn) on port 8000, bundle sets from the
# /models volume. Build from the repository root:
#   docker build -f docker/service.Dockerfile -t bucketfill-service .
# Stages:
#   base    - slim Python 3.11, CPU torch from the PyTorch CPU index (the default PyPI torch
#             would pull a multi-GB CUDA build), then the project's full install (`full`:
#             the models, the service) WITHOUT development extras;
#   bundle  - runs scripts/build_image_bundle.sh: simulator trials, then `bucketfill train`
#             (sizes via the BUNDLE_* build arguments);
#   service - base + the trained bundle set in /opt/bucketfill/seed-models, a non-root user,
#             the entry point that seeds an empty /models from it, HEALTHCHECK on /readyz.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS base
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN pip install --no-cache-dir "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"
WORKDIR /opt/bucketfill/src
COPY pyproject.toml README.md ./
COPY core/ core/
COPY models/ models/
COPY sim/ sim/
COPY client/ client/
COPY service/ service/
COPY cli/ cli/
COPY experiments/ experiments/
# the project's full install, no dev extras; torch is already satisfied by the CPU build above
RUN pip install --no-cache-dir "/opt/bucketfill/src[full]" \
    && python -c "import torch, bucketfill.service.app; print('torch', torch.__version__)"

FROM base AS bundle
ARG BUNDLE_TRIALS=250
ARG BUNDLE_FILL_POINTS=200
ARG BUNDLE_SOIL_POINTS=500
ARG BUNDLE_SEED=0
COPY scripts/build_image_bundle.sh /opt/bucketfill/build_image_bundle.sh
RUN BUNDLE_TRIALS="${BUNDLE_TRIALS}" BUNDLE_FILL_POINTS="${BUNDLE_FILL_POINTS}" \
    BUNDLE_SOIL_POINTS="${BUNDLE_SOIL_POINTS}" BUNDLE_SEED="${BUNDLE_SEED}" \
    /opt/bucketfill/build_image_bundle.sh /opt/bucketfill/seed-models

FROM base AS service
RUN groupadd --system --gid 10001 bucketfill \
    && useradd --system --uid 10001 --gid bucketfill --create-home --home-dir /home/bucketfill \
       bucketfill \
    && mkdir -p /models \
    && chown bucketfill:bucketfill /models
COPY --from=bundle --chown=bucketfill:bucketfill /opt/bucketfill/seed-models \
     /opt/bucketfill/seed-models
COPY docker/service-entrypoint.sh /usr/local/bin/bucketfill-service-entrypoint.sh
# the scoop optimiser's compiled Newton loop (numba), compiled once here into a cache the
# service user reads (and may add to): a fresh container loads it in well under a second
ENV NUMBA_CACHE_DIR=/opt/bucketfill/numba-cache
RUN python -c "from bucketfill.models import compiled; assert compiled.warm()" \
    && chown -R bucketfill:bucketfill /opt/bucketfill/numba-cache
WORKDIR /home/bucketfill
USER 10001:10001
ENV BUCKETFILL_SEED_MODELS=/opt/bucketfill/seed-models \
    BUCKETFILL_SEED_TARGET=/models
VOLUME ["/models"]
EXPOSE 8000
# ready = the bundles are loaded (/readyz 200); a 503 or no answer raises, i.e. exit status 1
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
ENTRYPOINT ["/bin/sh", "/usr/local/bin/bucketfill-service-entrypoint.sh"]
CMD ["bucketfill", "serve", "--model-dir", "/models", "--host", "0.0.0.0", "--port", "8000"]
