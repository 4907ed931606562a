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
ARG TORCH_INDEX=https://download.pytorch.org/whl

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# open3d links libusb and libgomp at import; curl serves the health checks
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 curl \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
RUN pip install --index-url "${TORCH_INDEX}/${VARIANT}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md ./
COPY schemas schemas
COPY pipeline pipeline
COPY workers workers
COPY service service
RUN pip install . \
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
