#!/usr/bin/env bash
# The caesar image, built and run: `docker/image.sh build` (make image), `docker/image.sh test` (make image-test).
# build: `docker build` where a Docker daemon answers, else buildah (chroot isolation, vfs storage, no daemon).
#   The base is PYTHON_IMAGE (python:3.11-slim-bookworm); when no registry answers, a Debian bookworm base with
#   python3 made by mmdebstrap. torch comes from the pip configuration this machine has (`pip config list`, PIP_*):
#   its local wheel folders are mounted into the build and named in PIP_FIND_LINKS / PIP_*INDEX_URL; with none,
#   from the PyTorch index (TORCH_INDEX). buildah and mmdebstrap are installed with apt-get where missing.
# test: in the image, `caesar --help`, `caesar synth` and `caesar label --local` on a tiny archive; then
#   `caesar serve` (host network) answering /healthz and a job submitted from outside; and a Ray head plus one
#   worker (two processes with their own `ray start`) with that job's actors on the worker. Prints the image
#   size and the build time.
set -euo pipefail
cd "$(dirname "$0")/.."

IMAGE=${IMAGE:-caesar:cpu}
PYTHON_IMAGE=${PYTHON_IMAGE:-python:3.11-slim-bookworm}
LOCAL_BASE=localhost/caesar-base:bookworm
WORK=build/image  # the base's tarball, the build time, the test's archive and logs (ignored by git)
SUDO=$([ "$(id -u)" = 0 ] || echo sudo)
BUILDAH=(buildah --storage-driver vfs)
HEAD_PORT=${CAESAR_IMAGE_TEST_RAY_PORT:-6390}
API_PORT=${CAESAR_IMAGE_TEST_PORT:-8790}
mkdir -p "$WORK"

log() { printf '== %s\n' "$*" >&2; }

apt_install() {  # the Debian packages of the commands named, where a command is missing
    local missing=()
    for pair in "$@"; do command -v "${pair%%:*}" >/dev/null || missing+=("${pair#*:}"); done
    [ ${#missing[@]} -eq 0 ] && return
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
}

have_docker() { command -v docker >/dev/null && docker info >/dev/null 2>&1; }

have_image() { "${BUILDAH[@]}" inspect --type image "$1" >/dev/null 2>&1; }

base_image() {  # PYTHON_IMAGE when it is here or a registry gives it, else the local mmdebstrap base
    if have_image "$PYTHON_IMAGE" || timeout 120 "${BUILDAH[@]}" pull -q "$PYTHON_IMAGE" >/dev/null 2>&1; then
        echo "$PYTHON_IMAGE"
        return
    fi
    if ! have_image "$LOCAL_BASE"; then
        log "no registry gives $PYTHON_IMAGE: a Debian bookworm base with python3 (mmdebstrap)"
        apt_install mmdebstrap:mmdebstrap
        $SUDO mmdebstrap --quiet --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
            bookworm "$WORK/base.tar"
        local ctr
        ctr=$("${BUILDAH[@]}" from scratch)
        "${BUILDAH[@]}" add "$ctr" "$WORK/base.tar" / >/dev/null
        "${BUILDAH[@]}" config --cmd /bin/bash --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin "$ctr"
        "${BUILDAH[@]}" commit -q "$ctr" "$LOCAL_BASE" >/dev/null
        "${BUILDAH[@]}" rm "$ctr" >/dev/null
        rm -f "$WORK/base.tar"
    fi
    echo "$LOCAL_BASE"
}

pip_sources() {  # lines KEY=VALUE of pip's sources and CA bundle here (PIP_* over `pip config`), e.g. PIP_FIND_LINKS=/opt/wheels
    python3 - <<'EOF'
import os, subprocess
listed = subprocess.run(["python3", "-m", "pip", "config", "list"], capture_output=True, text=True).stdout
config = {}
for line in listed.splitlines():
    key, _, value = line.partition("=")
    config[key.split(".", 1)[-1]] = value.strip("'\"")
for key in ("index-url", "extra-index-url", "find-links", "cert"):
    env = "PIP_" + key.upper().replace("-", "_")
    value = os.environ.get(env, config.get(key, ""))
    if value:
        print(f"{env}={value}")
EOF
}

build() {
    local start args=() volumes=() local_sources=0
    start=$(date +%s)
    while IFS='=' read -r key value; do
        args+=(--build-arg "$key=$value")
        for source in $value; do  # local folders and files are mounted into the build at the same path
            local path=${source#file://}
            # a local index's pages link to files beside it (../../files/...): its parent folder goes in
            [[ $key == *INDEX_URL && $source == file://* ]] && path=$(dirname "$path")
            [ -e "$path" ] || continue
            volumes+=(--volume "$path:$path:ro")
            [ "$key" = PIP_CERT ] || local_sources=1
        done
    done < <(pip_sources)
    # with local wheel folders, torch comes from them (the CPU build these machines keep), not the PyTorch index
    [ "$local_sources" = 1 ] && [ -z "${TORCH_INDEX+set}" ] && args+=(--build-arg TORCH_INDEX=)
    [ -n "${TORCH_INDEX:-}" ] && args+=(--build-arg "TORCH_INDEX=$TORCH_INDEX")
    [ -n "${VARIANT:-}" ] && args+=(--build-arg "VARIANT=$VARIANT")
    local previous
    previous=$("${BUILDAH[@]}" images --quiet "$IMAGE" 2>/dev/null || true)
    if have_docker; then
        log "docker build $IMAGE from $PYTHON_IMAGE"
        docker build -f docker/Dockerfile --build-arg "PYTHON_IMAGE=$PYTHON_IMAGE" "${args[@]}" -t "$IMAGE" .
    else
        apt_install buildah:buildah
        local base
        base=$(base_image)
        log "buildah bud $IMAGE from $base (${#volumes[@]} local pip folders mounted)"
        "${BUILDAH[@]}" bud --isolation chroot --network host -f docker/Dockerfile \
            --ignorefile docker/Dockerfile.dockerignore --build-arg "PYTHON_IMAGE=$base" \
            "${args[@]}" "${volumes[@]}" -t "$IMAGE" .
        # the image this build replaced, now untagged: vfs keeps every image as a full copy
        if [ -n "$previous" ] && [ "$previous" != "$("${BUILDAH[@]}" images --quiet "$IMAGE")" ]; then
            "${BUILDAH[@]}" rmi "$previous" >/dev/null 2>&1 || true
        fi
    fi
    echo "$(($(date +%s) - start))" >"$WORK/build_seconds"
    log "built $IMAGE in $(cat "$WORK/build_seconds") s"
}

# --- image-test ---------------------------------------------------------------------------------------------

CONTAINERS=()
GROUPS_STARTED=()  # the background runs, each its own process group (set -m): Ray's processes go with them
any_alive() {
    local pid
    for pid in "${GROUPS_STARTED[@]}"; do kill -0 -- "-$pid" 2>/dev/null && return 0; done
    return 1
}
cleanup() {
    local pid _
    for pid in "${GROUPS_STARTED[@]}"; do kill -TERM -- "-$pid" 2>/dev/null || true; done
    for _ in $(seq 20); do
        any_alive || break
        sleep 1
    done
    for pid in "${GROUPS_STARTED[@]}"; do kill -KILL -- "-$pid" 2>/dev/null || true; done
    [ ${#CONTAINERS[@]} -eq 0 ] || "${BUILDAH[@]}" rm "${CONTAINERS[@]}" >/dev/null 2>&1 || true
}

container() {  # container VAR: a new working container of the image, its name in VAR (and removed at exit)
    local new
    new=$("${BUILDAH[@]}" from --pull-never "$IMAGE")
    CONTAINERS+=("$new")
    printf -v "$1" %s "$new"
}

in_image() {  # in_image CONTAINER COMMAND...: run in the image, host network, the test folder at /work
    local ctr=$1
    shift
    "${BUILDAH[@]}" run --isolation chroot --network host --volume "$PWD/$WORK/run:/work" \
        --env RAY_AUTH_MODE=token --env "RAY_AUTH_TOKEN=$TOKEN" \
        --env "CAESAR_TOKEN=$TOKEN" --env CAESAR_DATA_ROOTS=/work --env CAESAR_STORE_ROOTS=/work/stores \
        --env CAESAR_JOB_DB=/work/jobs.duckdb --env CAESAR_RAY_ADDRESS="127.0.0.1:$HEAD_PORT" "$ctr" -- "$@"
}

wait_for() {  # wait_for SECONDS DESCRIPTION COMMAND...: until the command succeeds
    local deadline=$(($(date +%s) + $1)) what=$2
    shift 2
    until "$@" >/dev/null 2>&1; do
        [ "$(date +%s)" -lt "$deadline" ] || { log "timed out waiting for $what"; return 1; }
        sleep 2
    done
}

api() {  # api METHOD PATH [JSON]: the service from outside the image
    curl -fsS -X "$1" -H "Authorization: Bearer $TOKEN" -H 'Content-Type: application/json' \
        ${3:+--data "$3"} "http://127.0.0.1:$API_PORT$2"
}

image_test() {
    have_docker && { log "image-test runs the image with buildah; with Docker, use docker/compose.yaml"; exit 2; }
    have_image "$IMAGE" || { log "no image $IMAGE: run make image first"; exit 2; }
    trap cleanup EXIT
    TOKEN=$(python3 -c 'import secrets; print(secrets.token_hex(16))')
    rm -rf "$WORK/run" && mkdir -p "$WORK/run/stores" && chmod -R 777 "$WORK/run"
    local start head worker
    start=$(date +%s)

    log "caesar --help, synth and label --local in the image"
    container head  # the CLI's runs first, then the Ray head and the service (vfs copies the image per container)
    in_image "$head" caesar --help | grep -q "label"
    in_image "$head" caesar synth --out /work/archive --sequences 08:test:2,09:test:2 --layouts kitti >/dev/null
    in_image "$head" env CAESAR_RAY_NUM_CPUS=2 caesar label --local --archive-root /work/archive/kitti \
        --store /work/stores/local --teacher-version t0 --small --segmenter oracle --split test --max-pairs 2 \
        --workers 1 >/dev/null 2>"$WORK/run/label.log" || { tail -20 "$WORK/run/label.log"; exit 1; }
    in_image "$head" caesar store stats /work/stores/local --epoch 0 --json >"$WORK/run/local.json"
    python3 -c 'import json, sys; s = json.load(open(sys.argv[1])); assert s["by_status"] == {"ok": 2}, s' \
        "$WORK/run/local.json"

    log "a Ray head and one worker, each its own ray start from the image"
    container worker
    set -m  # background runs in their own process groups, stopped as a whole at exit
    in_image "$head" ray start --head --port="$HEAD_PORT" --num-cpus=0 --include-dashboard=false --block \
        >"$WORK/run/head.log" 2>&1 &
    GROUPS_STARTED+=($!)
    wait_for 120 "the Ray head" in_image "$head" ray health-check --address "127.0.0.1:$HEAD_PORT"
    in_image "$worker" ray start --address="127.0.0.1:$HEAD_PORT" --num-cpus=2 --block >"$WORK/run/worker.log" 2>&1 &
    GROUPS_STARTED+=($!)

    # the service is the cluster's driver: it runs beside the head's raylet (a driver needs one on its node)
    log "caesar serve on the head's node, /healthz and one job from outside the image"
    in_image "$head" caesar serve --host 127.0.0.1 --port "$API_PORT" --log-level warning \
        >"$WORK/run/serve.log" 2>&1 &
    GROUPS_STARTED+=($!)
    wait_for 180 "the service's /healthz" api GET /healthz
    api GET /ui/app.js >/dev/null  # the dashboard's files are in the installed package
    local spec job state
    spec='{"archive_root": "/work/archive/kitti", "store": "cluster", "teacher": {"version": "t0", "small": true},
           "segmenter": {"name": "oracle"}, "pairs": {"split": "test", "max_pairs": 2}, "shard_size": 1}'
    job=$(api POST /jobs "$spec" | python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])')
    state=""
    for _ in $(seq 300); do
        state=$(api GET "/jobs/$job" | python3 -c 'import json, sys; print(json.load(sys.stdin)["state"])')
        case $state in succeeded | failed | cancelled) break ;; esac
        sleep 2
    done
    [ "$state" = succeeded ] || { log "job $job: $state"; api GET "/jobs/$job"; tail -30 "$WORK/run/serve.log"; exit 1; }
    # the head has no CPUs: the labeler actors ran on the worker, whose Ray logs name them
    in_image "$worker" sh -c 'grep -l ":actor_name:ShardLabeler" /tmp/ray/session_latest/logs/worker-*.out' >/dev/null
    if in_image "$head" sh -c 'grep -l ":actor_name:ShardLabeler" /tmp/ray/session_latest/logs/worker-*.out' \
        >/dev/null 2>&1; then
        log "a labeler actor ran on the head"
        exit 1
    fi

    log "image-test passed in $(($(date +%s) - start)) s"
    printf 'image %s: %s, built in %s s\n' "$IMAGE" "$("${BUILDAH[@]}" images --noheading --format '{{.Size}}' "$IMAGE")" \
        "$(cat "$WORK/build_seconds" 2>/dev/null || echo '?')"
}

case ${1:-} in
build) build ;;
test) image_test ;;
*)
    echo "usage: docker/image.sh build|test" >&2
    exit 2
    ;;
esac
