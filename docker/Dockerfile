# The caesar image. CPU by default; a CUDA build of torch with --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124
# Build from the project root: docker build -f docker/Dockerfile -t caesar .
FROM python:3.11-slim

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

# open3d links libusb and libgomp at import
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
RUN pip install --no-cache-dir --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md ./
COPY schemas schemas
COPY pipeline pipeline
COPY workers workers
COPY service service
RUN pip install --no-cache-dir .

RUN useradd --create-home caesar
USER caesar
ENTRYPOINT ["caesar"]
CMD ["--help"]
