# A Ray head, N CPU workers (and optional GPU workers), and the API, sharing one label-store volume.
#   export CAESAR_TOKEN=$(openssl rand -hex 24)   # the API's bearer token and Ray's auth token
#   docker compose -f docker/compose.yaml up -d --scale ray-worker=4
#   docker compose -f docker/compose.yaml --profile gpu up -d --scale ray-worker-gpu=2   # GPU nodes too
# Archives are read from ${CAESAR_ARCHIVES:-./data} (mounted read-only at /data in every node).
# Archives and stores in buckets instead (no shared disk needed): set the standard AWS variables, which every node
# passes through, and allow the prefixes, e.g. CAESAR_DATA_ROOTS=/data,s3://lidar/kitti and
# CAESAR_STORE_ROOTS=/stores,s3://labels. The "s3" profile adds a local S3-compatible server (MinIO) for that:
#   export AWS_ENDPOINT_URL=http://s3:9000 AWS_ACCESS_KEY_ID=caesar AWS_SECRET_ACCESS_KEY=$(openssl rand -hex 16)
#   docker compose -f docker/compose.yaml --profile s3 up -d   # creates the bucket ${CAESAR_BUCKET:-caesar}
name: caesar

x-node: &node
  image: ${CAESAR_IMAGE:-caesar:cpu}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      VARIANT: ${CAESAR_VARIANT:-cpu}
  # Ray keeps its object store in /dev/shm; Docker's 64 MB default makes it spill to disk
  shm_size: ${CAESAR_SHM_SIZE:-4gb}
  environment: &env
    CAESAR_TOKEN: ${CAESAR_TOKEN:?set CAESAR_TOKEN}
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN: ${CAESAR_TOKEN:?set CAESAR_TOKEN}
    CAESAR_DATA_ROOTS: ${CAESAR_DATA_ROOTS:-/data}
    CAESAR_STORE_ROOTS: ${CAESAR_STORE_ROOTS:-/stores}
    # the standard AWS configuration, passed through when set (endpoint, keys, region, profile)
    AWS_ENDPOINT_URL:
    AWS_ACCESS_KEY_ID:
    AWS_SECRET_ACCESS_KEY:
    AWS_DEFAULT_REGION:
    AWS_PROFILE:
  volumes:
    - ${CAESAR_ARCHIVES:-./data}:/data:ro
    - stores:/stores
  restart: unless-stopped

services:
  ray-head:
    <<: *node
    hostname: ray-head
    # no labeler actors on the head: it schedules, the workers label
    entrypoint: ["ray", "start", "--head", "--port=6379", "--num-cpus=0", "--include-dashboard=false", "--block"]
    healthcheck:
      test: ["CMD", "ray", "health-check", "--address", "ray-head:6379"]
      interval: 10s
      timeout: 5s
      retries: 12

  ray-worker:
    <<: *node
    entrypoint: ["ray", "start", "--address=ray-head:6379", "--block"]
    depends_on:
      ray-head:
        condition: service_healthy

  ray-worker-gpu:
    <<: *node
    image: ${CAESAR_GPU_IMAGE:-caesar:cu124}
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        VARIANT: cu124
    profiles: ["gpu"]
    entrypoint: ["ray", "start", "--address=ray-head:6379", "--num-gpus=1", "--block"]
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  api:
    <<: *node
    # a Ray driver needs a raylet on its own node: the API's container joins the cluster as a node without CPUs
    # (no labeler actors on it), then runs the service in one process on purpose: it owns the job table and
    # runs the job driver (no --workers N)
    entrypoint: ["sh", "-c", "ray start --address=ray-head:6379 --num-cpus=0 && exec caesar \"$$@\"", "api"]
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *env
      CAESAR_RAY_ADDRESS: ray-head:6379
      CAESAR_JOB_DB: /state/jobs.duckdb
      CAESAR_MAX_SHARD_SIZE: "256"
    volumes:
      - ${CAESAR_ARCHIVES:-./data}:/data:ro
      - stores:/stores
      - state:/state
    ports:
      - "${CAESAR_PORT:-8000}:8000"
    depends_on:
      ray-head:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://localhost:8000/healthz"]
      interval: 10s
      timeout: 5s
      retries: 6

  s3:
    # a local S3-compatible bucket server for archives and stores (profile "s3"); its keys are the AWS ones above
    image: ${CAESAR_S3_IMAGE:-minio/minio:RELEASE.2025-04-22T22-12-26Z}
    profiles: ["s3"]
    command: ["server", "/buckets", "--address", ":9000"]
    environment:
      MINIO_ROOT_USER: ${AWS_ACCESS_KEY_ID:?set AWS_ACCESS_KEY_ID for the s3 profile}
      MINIO_ROOT_PASSWORD: ${AWS_SECRET_ACCESS_KEY:?set AWS_SECRET_ACCESS_KEY for the s3 profile}
    volumes:
      - buckets:/buckets
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 10s
      timeout: 5s
      retries: 6
    restart: unless-stopped

  s3-bucket:
    # one-shot: create the bucket the nodes use (s3fs is in the image; exists_ok when it is there already)
    <<: *node
    profiles: ["s3"]
    entrypoint: ["python", "-c", "import os, s3fs; s3fs.S3FileSystem().mkdir(os.environ['CAESAR_BUCKET'], exist_ok=True)"]
    environment:
      <<: *env
      CAESAR_BUCKET: ${CAESAR_BUCKET:-caesar}
    restart: "no"
    depends_on:
      s3:
        condition: service_healthy

volumes:
  stores: # the label stores: every node writes shards here, the API reads them
  state: # the API's job table
  buckets: # the s3 profile's bucket server
