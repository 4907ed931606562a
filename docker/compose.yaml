# A Ray head, N CPU workers (and optional GPU workers), and the API, sharing one label-store volume.
#   export CAESAR_TOKEN=$(openssl rand -hex 24)   # the API's bearer token and Ray's auth token
#   docker compose -f docker/compose.yaml up -d --scale ray-worker=4
#   docker compose -f docker/compose.yaml --profile gpu up -d --scale ray-worker-gpu=2   # GPU nodes too
# Archives are read from ${CAESAR_ARCHIVES:-./data} (mounted read-only at /data in every node).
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
    CAESAR_DATA_ROOTS: /data
    CAESAR_STORE_ROOTS: /stores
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
    # one process on purpose: it owns the job table and runs the job driver (no --workers N)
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

volumes:
  stores: # the label stores: every node writes shards here, the API reads them
  state: # the API's job table
