#!/usr/bin/env bash
# Build the Docker image with podman on a machine without a Docker engine or registry access,
# and run the test suite inside the build (the `test` stage of the Dockerfile runs `make test`).
#
# Why a script: where `docker build .` works, nothing here is needed. Where it does not (no
# engine, no registry, containers cannot be started), this repeats the whole recipe:
#   1. install podman and debootstrap (Debian/Ubuntu, as root) when missing;
#   2. when no `python:3.11-slim` image is present, make a stand-in for it: Debian bookworm
#      (debootstrap, minbase) with this machine's own CPython 3.11 copied into /usr/local, as the
#      official image has it;
#   3. `podman build --isolation=chroot` of the `test` target (the suite runs inside the build,
#      since `podman run` may not work), then of the default target, tagged `carrl:latest`.
# pip inside the build uses the CA bundle and the local wheel folder of this machine's pip
# (`pip config list`), mounted read-only and passed as the Dockerfile's PIP_CERT and
# PIP_FIND_LINKS build arguments (empty by default, so the Dockerfile works anywhere).
#
# Usage: tools/build_docker.sh [--rebuild-base] [--no-test]
# Environment: PYTHON (the CPython 3.11 to copy, default python3), WORK (scratch folder, default
# /var/tmp/carrl-docker), MIRROR (Debian mirror for debootstrap), IMAGE (default carrl),
# CA_BUNDLE / WHEELS (override what pip's configuration says).
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PYTHON=${PYTHON:-python3}
WORK=${WORK:-/var/tmp/carrl-docker}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
IMAGE=${IMAGE:-carrl}
BASE=docker.io/library/python:3.11-slim
REBUILD_BASE=0
RUN_TESTS=1

for arg in "$@"; do
  case "$arg" in
    --rebuild-base) REBUILD_BASE=1 ;;
    --no-test) RUN_TESTS=0 ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "build_docker.sh: unknown argument $arg (see --help)" >&2; exit 2 ;;
  esac
done

log() { echo "[build_docker] $*"; }

install_tools() {
  local missing=()
  command -v podman >/dev/null || missing+=(podman)
  command -v debootstrap >/dev/null || missing+=(debootstrap)
  if ((${#missing[@]})); then
    if [[ $(id -u) -ne 0 ]] || ! command -v apt-get >/dev/null; then
      echo "build_docker.sh: please install ${missing[*]} (needs root and apt-get)" >&2
      exit 1
    fi
    log "installing ${missing[*]}"
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${missing[@]}"
  fi
}

# The stand-in for python:3.11-slim: Debian bookworm + the runtime libraries CPython links
# against + CPython in /usr/local (without its site-packages, test suite and helper scripts).
make_base() {
  local prefix version rootfs="$WORK/rootfs"
  prefix=$("$PYTHON" -c 'import sys; print(sys.base_prefix)')
  version=$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
  if [[ $version != 3.11 ]]; then
    echo "build_docker.sh: $PYTHON is Python $version; the stand-in needs a CPython 3.11" >&2
    exit 1
  fi
  [[ $(id -u) -eq 0 ]] || { echo "build_docker.sh: making the base image needs root" >&2; exit 1; }
  log "making a stand-in $BASE from debootstrap and $prefix"
  rm -rf "$rootfs"
  mkdir -p "$rootfs"
  debootstrap --variant=minbase bookworm "$rootfs" "$MIRROR"
  chroot "$rootfs" apt-get update -q
  chroot "$rootfs" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q \
    --no-install-recommends libssl3 libffi8 libsqlite3-0 libbz2-1.0 liblzma5 zlib1g \
    libreadline8 libncursesw6 libuuid1 libgdbm6 libexpat1 ca-certificates
  tar -C "$prefix" -c \
    --exclude="./lib/python$version/site-packages/*" --exclude="./lib/python$version/test" \
    . | tar -C "$rootfs/usr/local" -x
  # bin/: only the interpreter (pip, idle, pydoc, *-config carry this machine's paths).
  find "$rootfs/usr/local/bin" -mindepth 1 \
    ! -name python ! -name python3 ! -name "python$version" -delete
  echo /usr/local/lib >"$rootfs/etc/ld.so.conf.d/local.conf"
  chroot "$rootfs" ldconfig
  chroot "$rootfs" /usr/local/bin/python3 -m ensurepip --default-pip
  chroot "$rootfs" apt-get clean
  rm -rf "$rootfs"/var/lib/apt/lists/*
  tar -C "$rootfs" -c . | podman import \
    --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' - "$BASE"
  rm -rf "$rootfs"
}

# The value of one pip setting (`cert`, `find-links`) as this machine's pip sees it; the
# environment (PIP_*) wins over the configuration files, as in pip itself.
pip_setting() {
  "$PYTHON" -m pip config list 2>/dev/null \
    | sed -n "s/^[^.]*\.$1='\(.*\)'\$/\1/p" | tail -n 1
}

install_tools
mkdir -p "$WORK"
if ((REBUILD_BASE)) || ! podman image exists "$BASE"; then
  make_base
else
  log "using the existing $BASE ($(podman image inspect --format '{{.Created}}' "$BASE"))"
fi

build_args=()
ca_bundle=${CA_BUNDLE-$(pip_setting cert)}
if [[ -n $ca_bundle && -f $ca_bundle ]]; then
  build_args+=(-v "$ca_bundle:/host-ca.crt:ro" --build-arg PIP_CERT=/host-ca.crt)
fi
wheels=${WHEELS-$(pip_setting find-links)}
links=()
for folder in $wheels; do  # find-links may list several folders
  if [[ -d $folder ]]; then
    build_args+=(-v "$folder:$folder:ro")
    links+=("$folder")
  fi
done
if ((${#links[@]})); then
  build_args+=(--build-arg "PIP_FIND_LINKS=${links[*]}")
fi
log "pip inside the build: cert=${ca_bundle:-none} find-links=${links[*]:-none}"

cd "$ROOT"
if ((RUN_TESTS)); then
  log "building target test (runs make test inside the build)"
  podman build --isolation=chroot --target test -t "$IMAGE:test" "${build_args[@]}" .
fi
log "building $IMAGE:latest"
podman build --isolation=chroot -t "$IMAGE:latest" "${build_args[@]}" .
podman image ls "$IMAGE"
