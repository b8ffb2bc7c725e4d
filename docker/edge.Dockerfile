# syntax=docker/dockerfile:1
# The bucketfill edge client (`bucketfill-edge`): the edge install (`edge`: no torch, gpytorch,
# fastapi, uvicorn or matplotlib; the local heuristic fallback is numpy) with the hardware
# extras: ur_rtde for the UR10e (`robot`) and pyrealsense2 for the RealSense camera (`camera`;
# needs Debian's libusb-1.0-0).
# Build from the repository root:
#   docker build -f docker/edge.Dockerfile -t bucketfill-edge .
# The image also carries, for the compose `ursim` profile (URSim has no camera and no soil), one
# depth frame of the simulated soil bin to replay and the start pose that goes with it
# (/opt/bucketfill/replay/, written by docker/record_sim_depth.py).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
# libusb-1.0-0: pyrealsense2 does not import without it (version of Debian 12, the base's release)
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0=2:1.0.26-1 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/bucketfill/src
# every part's source (setuptools lists them all); only the edge's dependencies are installed
COPY pyproject.toml README.md ./
COPY core/ core/
COPY models/ models/
COPY sim/ sim/
COPY client/ client/
COPY service/ service/
COPY cli/ cli/
COPY experiments/ experiments/
# the build fails unless the hardware SDKs import and no module of the `full` extra is there
RUN pip install --no-cache-dir "/opt/bucketfill/src[edge,robot,camera]" \
    && python -c "import rtde_control, rtde_receive, dashboard_client, pyrealsense2, bucketfill.client.cli" \
    && python -c "import importlib.util as u, sys; sys.exit(any(u.find_spec(m) for m in ('torch', 'gpytorch', 'fastapi', 'uvicorn', 'matplotlib')))"
COPY docker/edge-ursim-entrypoint.sh docker/record_sim_depth.py /opt/bucketfill/
RUN mkdir -p /opt/bucketfill/replay \
    && python /opt/bucketfill/record_sim_depth.py /opt/bucketfill/replay/sim-soil.npz \
       --pose-file /opt/bucketfill/replay/start-pose.txt \
    && groupadd --system --gid 10001 bucketfill \
    && useradd --system --uid 10001 --gid bucketfill --groups plugdev --create-home \
       --home-dir /home/bucketfill bucketfill \
    && mkdir -p /data \
    && chown bucketfill:bucketfill /data
WORKDIR /home/bucketfill
USER 10001:10001
# the trial log (SQLite) lives here
VOLUME ["/data"]
ENTRYPOINT ["bucketfill-edge"]
CMD ["--help"]
