# The caesar image: the CLI, the REST service, and Ray head / worker nodes (docker/compose.yaml).
# Build from the project root. CPU (default):
#   docker build -f docker/Dockerfile -t caesar:cpu .
# CUDA (torch's CUDA wheels bundle the CUDA runtime; the host needs the NVIDIA driver + container toolkit):
#   docker build -f docker/Dockerfile --build-arg VARIANT=cu124 -t caesar:cu124 .
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
FROM ${PYTHON_IMAGE}

# cpu, or a CUDA tag of the PyTorch wheel index (cu118, cu121, cu124, ...)
ARG VARIANT=cpu
ARG TORCH_VERSION=2.13.0
# empty: torch comes from the pip sources below instead (make image empties it when it mounts local wheel folders)
ARG TORCH_INDEX=https://download.pytorch.org/whl
# pip's sources, set only when the build is given them (make image passes the host's local wheel folders)
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
ARG PIP_FIND_LINKS
ARG PIP_CERT

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/caesar/bin:$PATH

# open3d links libusb, libgomp, libEGL, libGL and libX11 at import; curl serves the health checks
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libegl1 libgl1 libx11-6 curl \
    && rm -rf /var/lib/apt/lists/*

# a virtual environment: a Debian base's own python3 refuses system-wide pip installs
RUN python3 -m venv /opt/caesar
WORKDIR /app
RUN pip install ${TORCH_INDEX:+--index-url="${TORCH_INDEX}/${VARIANT}"} "torch==${TORCH_VERSION}"
COPY constraints/dev.txt constraints/dev.txt
COPY pyproject.toml README.md ./
COPY schemas schemas
COPY pipeline pipeline
COPY workers workers
COPY service service
# the development pins for everything but torch, which is the image's own (TORCH_VERSION, VARIANT)
RUN grep -v '^torch==' constraints/dev.txt > /tmp/pins.txt \
    && pip install -c /tmp/pins.txt . \
    && rm /tmp/pins.txt \
    && groupadd --gid 1000 caesar \
    && useradd --uid 1000 --gid 1000 --create-home caesar \
    && mkdir -p /data /stores /state \
    && chown 1000:1000 /stores /state

USER 1000:1000
# the service's defaults inside the image; compose overrides them
ENV CAESAR_DATA_ROOTS=/data \
    CAESAR_STORE_ROOTS=/stores \
    CAESAR_JOB_DB=/state/jobs.duckdb
EXPOSE 8000 6379
ENTRYPOINT ["caesar"]
CMD ["--help"]
