#!/usr/bin/env bash
# `make image`: build the service image on a host that reaches Debian's packages and PyPI
# but no container registry.
#
#   1. the Docker engine: Debian's docker.io (and debootstrap), installed once with apt-get;
#      dockerd is started as root when it is not running;
#   2. the base image: a debootstrap of Debian bookworm (python3 is 3.11) with python3-venv,
#      imported with `docker import` (OpenCV's headless wheel and pybullet's bundle every
#      library they load beyond libc and libstdc++: no libGL, no GLib);
#   3. the wheelhouse: `pip wheel -c constraints.txt` of the runtime dependencies, on the host;
#   4. `docker build` with that base as FROM and the wheelhouse installed with --no-index.
#
# Steps 2 and 3 are cached (the base image by its tag, the wheelhouse by a hash of
# pyproject.toml + constraints.txt), so a second run only does step 4.
# Elsewhere, build the ordinary way: `docker build -t cell-controller .`.
set -euo pipefail

cd "$(dirname "$0")/.."
IMAGE=${IMAGE:-cell-controller:latest}
BASE_IMAGE=${BASE_IMAGE:-cell-base:bookworm-py311}
SUITE=${SUITE:-bookworm}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
CACHE=${CACHE:-build/image}
WHEELS=docker/wheels
PYTHON=${PYTHON:-python3}
# What the Dockerfile's default base (python:3.11-slim-bookworm) has and the cell uses.
BASE_PACKAGES=python3,python3-venv

log() { printf '== image: %s\n' "$*"; }
die() { printf 'image: %s\n' "$*" >&2; exit 1; }

mkdir -p "$CACHE" "$WHEELS"

# --- 1. the engine ------------------------------------------------------------------------
need_apt=()
command -v dockerd >/dev/null || need_apt+=(docker.io)
command -v debootstrap >/dev/null || need_apt+=(debootstrap)
if ((${#need_apt[@]})); then
    [[ $(id -u) == 0 ]] || die "install ${need_apt[*]} first (one-time host setup):
    sudo apt-get install --no-install-recommends ${need_apt[*]}"
    log "one-time host setup: apt-get install ${need_apt[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi
if ! docker info >/dev/null 2>&1; then
    [[ $(id -u) == 0 ]] || die "the Docker daemon is not running; start it as root: sudo dockerd &"
    log "starting dockerd (log: /var/log/dockerd.log)"
    nohup dockerd >/var/log/dockerd.log 2>&1 &
    for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 0.5; done
    docker info >/dev/null 2>&1 || die "dockerd did not start; see /var/log/dockerd.log"
fi

# --- 2. the base image --------------------------------------------------------------------
label() { docker image inspect -f '{{index .Config.Labels "cell.base.packages"}}' "$1" 2>/dev/null; }
if [[ $(label "$BASE_IMAGE") == "$BASE_PACKAGES" ]]; then
    log "base image $BASE_IMAGE: cached"
else
    [[ $(id -u) == 0 ]] || die "debootstrap needs root to build the base image $BASE_IMAGE"
    root=$(mktemp -d /var/tmp/cell-rootfs.XXXXXX)
    trap 'rm -rf "$root"' EXIT
    log "debootstrap $SUITE into $root (a few minutes, once)"
    debootstrap --variant=minbase --include="$BASE_PACKAGES" "$SUITE" "$root" "$MIRROR" \
        >"$CACHE/debootstrap.log" 2>&1 || die "debootstrap failed; see $CACHE/debootstrap.log"
    # an image's apt starts with empty lists and keeps no downloaded .debs
    rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/archives/*.deb
    log "docker import -> $BASE_IMAGE"
    tar -C "$root" -c . | docker import \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV LANG=C.UTF-8' \
        --change "LABEL cell.base.packages=$BASE_PACKAGES" \
        --change 'CMD ["python3"]' - "$BASE_IMAGE" >/dev/null
    rm -rf "$root"
    trap - EXIT
fi

# --- 3. the wheelhouse --------------------------------------------------------------------
key=$(cat pyproject.toml constraints.txt | sha256sum | cut -c1-16)
if [[ -f $WHEELS/.key && $(cat "$WHEELS/.key") == "$key" ]]; then
    log "wheelhouse $WHEELS: cached ($(find "$WHEELS" -name '*.whl' | wc -l) wheels)"
else
    # the wheels are for the image's interpreter: bookworm's python3 is 3.11
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' \
        || die "$PYTHON is not Python 3.11; set PYTHON=python3.11 (make image PYTHON=...)"
    log "pip wheel -c constraints.txt -> $WHEELS"
    find "$WHEELS" -name '*.whl' -delete
    # the runtime dependencies (not the project itself), and setuptools: the image builds
    # the project's own wheel offline, in an isolated environment that needs it
    "$PYTHON" - <<'PY' >"$CACHE/requirements.txt"
import tomllib
with open("pyproject.toml", "rb") as f:
    project = tomllib.load(f)["project"]
print("\n".join([*project["dependencies"], "setuptools"]))
PY
    "$PYTHON" -m pip wheel --quiet --disable-pip-version-check -c constraints.txt \
        -r "$CACHE/requirements.txt" -w "$WHEELS"
    echo "$key" >"$WHEELS/.key"
fi

# --- 4. the image -------------------------------------------------------------------------
log "docker build -> $IMAGE (FROM $BASE_IMAGE)"
# The classic builder: Debian's docker.io ships no buildx plugin, which a newer docker CLI
# needs for BuildKit; the Dockerfile builds the same under both.
DOCKER_BUILDKIT=0 docker build --quiet \
    --build-arg BASE="$BASE_IMAGE" \
    --build-arg PIP_INDEX=--no-index \
    -t "$IMAGE" . >/dev/null
log "built $IMAGE: $(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1/1e6}')"
