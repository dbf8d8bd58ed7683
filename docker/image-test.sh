#!/usr/bin/env bash
# `make image-test`: run the service image built by `make image` and check, over HTTP:
#
#   1. the server process runs as the image's non-root user (uid 10001, `cell`), with a
#      config file mounted read-only as a volume (its control.rate_hz shows in /status);
#   2. /health answers without a token, /status refuses a request without one (401) and
#      answers with it, and Docker's HEALTHCHECK reports the container healthy;
#   3. a calibration job's result survives a container restart on the store volume;
#   4. the token given in CELL_API_TOKEN never appears in the container's log;
#   5. `cell demo` passes inside the image (a container of its own; exit 0 = the tower stands).
#
# It prints how long it took. Not part of `make test`: it needs dockerd and the image.
set -euo pipefail

IMAGE=${IMAGE:-cell-controller:latest}
RUN_ID=cell-image-test-$$
NAME=$RUN_ID
VOLUME=$RUN_ID
TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
T0=$(date +%s)

log() { printf '== image-test: %s\n' "$*"; }
fail() {
    printf 'image-test FAILED: %s\n' "$*" >&2
    docker logs --tail 40 "$NAME" >&2 2>&1 || true
    exit 1
}
CONFIG=$(mktemp -d "/tmp/$RUN_ID.XXXXXX")
cleanup() {
    docker rm -f "$NAME" >/dev/null 2>&1 || true
    docker volume rm "$VOLUME" >/dev/null 2>&1 || true
    rm -rf "$CONFIG"
}
trap cleanup EXIT

docker image inspect "$IMAGE" >/dev/null 2>&1 || fail "no image $IMAGE: run make image first"

# curl against the published port; $1 = path, rest = extra curl arguments
api() {
    local path=$1
    shift
    curl -sS --max-time 10 "$@" "http://127.0.0.1:$PORT$path"
}
code() { api "$1" -o /dev/null -w '%{http_code}' "${@:2}"; }
auth=(-H "Authorization: Bearer $TOKEN")

wait_health() {
    for _ in $(seq 120); do
        [[ $(code /health 2>/dev/null) == 200 ]] && return 0
        sleep 0.5
    done
    fail "/health did not answer within 60 s"
}

# the operator's config, mounted read-only; readable by the container's user
printf 'control:\n  rate_hz: 100\n' >"$CONFIG/cell.yaml"
chmod 755 "$CONFIG" && chmod 644 "$CONFIG/cell.yaml"

start_container() {
    # published on loopback only: the image listens on 0.0.0.0 inside its own network
    docker run -d --name "$NAME" -e CELL_API_TOKEN="$TOKEN" \
        -v "$VOLUME:/srv/cell/var" -v "$CONFIG/cell.yaml:/etc/cell/cell.yaml:ro" \
        -p 127.0.0.1::8000 "$IMAGE" serve --config /etc/cell/cell.yaml >/dev/null
    PORT=$(docker port "$NAME" 8000/tcp | head -1 | sed 's/.*://')
    wait_health
}

log "serve: docker run $IMAGE with volume $VOLUME"
start_container
log "/health answers on 127.0.0.1:$PORT ($(api /health))"

uid=$(docker exec "$NAME" sed -n 's/^Uid:[[:space:]]*\([0-9]*\).*/\1/p' /proc/1/status)
user=$(docker exec "$NAME" id -un "$uid")
[[ $uid != 0 ]] || fail "the server process runs as root"
log "the server (pid 1) runs as uid $uid ($user)"

[[ $(code /status) == 401 ]] || fail "/status without a token did not answer 401"
[[ $(code /status "${auth[@]}") == 200 ]] || fail "/status with the token did not answer 200"
log "/status: 401 without the token, 200 with it"
rate=$(api /status "${auth[@]}" | python3 -c 'import json, sys; print(json.load(sys.stdin)["loop"]["rate_hz"])')
[[ $rate == 100.0 ]] || fail "the mounted config's control.rate_hz is not in force: $rate"
log "the mounted /etc/cell/cell.yaml is in force (loop rate_hz $rate)"

for _ in $(seq 60); do
    health=$(docker inspect -f '{{.State.Health.Status}}' "$NAME")
    [[ $health == healthy ]] && break
    sleep 1
done
[[ $health == healthy ]] || fail "HEALTHCHECK says $health after 60 s"
log "HEALTHCHECK: $health"

log "calibrate (a job on the simulated cell, virtual time)"
job=$(api /calibrate -X POST "${auth[@]}" | python3 -c 'import json, sys; print(json.load(sys.stdin)["job_id"])')
state=running
for _ in $(seq 600); do
    state=$(api "/jobs/$job" "${auth[@]}" | python3 -c 'import json, sys; print(json.load(sys.stdin)["state"])')
    [[ $state == queued || $state == running ]] || break
    sleep 1
done
[[ $state == succeeded ]] || fail "the calibration job $job ended $state"
before=$(api /calibration "${auth[@]}")
cal_id=$(python3 -c 'import json, sys; print(json.loads(sys.argv[1])["id"])' "$before")
log "calibration $cal_id stored on the volume"

log "docker restart"
docker restart "$NAME" >/dev/null
PORT=$(docker port "$NAME" 8000/tcp | head -1 | sed 's/.*://')
wait_health
after=$(api /calibration "${auth[@]}")
[[ $after == "$before" ]] || fail "the calibration after the restart differs: $after"
log "after the restart, GET /calibration is the same record ($cal_id)"

if docker logs "$NAME" 2>&1 | grep -qF -- "$TOKEN"; then
    fail "the container's log shows the API token"
fi
log "the token is not in the container's log"
docker rm -f "$NAME" >/dev/null

log "cell demo inside the image"
t_demo=$(date +%s)
docker run --rm --no-healthcheck --name "$NAME" "$IMAGE" demo >"/tmp/$RUN_ID-demo.log" 2>&1 \
    || { tail -30 "/tmp/$RUN_ID-demo.log" >&2; fail "cell demo failed in the image"; }
tail -8 "/tmp/$RUN_ID-demo.log"
rm -f "/tmp/$RUN_ID-demo.log"
log "cell demo passed in $(($(date +%s) - t_demo)) s"

log "passed in $(($(date +%s) - T0)) s"
