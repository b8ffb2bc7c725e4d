# syntax=docker/dockerfile:1
# The bucketfill edge client (`bucketfill-edge`) with the hardware extras: ur_rtde for the UR10e
# (`robot`) and pyrealsense2 for the RealSense camera (`camera`; needs Debian's libusb-1.0-0).
# Build from the repository root:
#   docker build -f docker/edge.Dockerfile -t bucketfill-edge .
# The image also carries, for the compose `ursim` profile (URSim has no camera and no soil), one
# depth frame of the simulated soil bin to replay and the start pose that goes with it
# (/opt/bucketfill/replay/, written by docker/record_sim_depth.py).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE}
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
# libusb-1.0-0: pyrealsense2 does not import without it (version of Debian 12, the base's release)
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0=2:1.0.26-1 \
    && rm -rf /var/lib/apt/lists/*
# CPU torch first (the project depends on torch; the default PyPI build is CUDA, several GB)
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
RUN pip install --no-cache-dir "/opt/bucketfill/src[robot,camera]" \
    && python -c "import rtde_control, rtde_receive, dashboard_client, pyrealsense2, bucketfill.client.cli"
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
