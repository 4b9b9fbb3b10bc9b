#!/usr/bin/env bash
# Stand-in images for `docker compose up` where Docker Hub cannot be reached (an offline workstation,
# a registry mirror that does not carry them): a Debian base made with debootstrap from the Debian
# mirror apt already uses, and on it Redis, the Redis exporter and Prometheus from Debian's packages.
# docker-compose.offline.yml (beside this script) runs the stack on them:
#
#   deploy/local-images.sh
#   docker compose -f docker-compose.yml -f deploy/docker-compose.offline.yml up --build
#
# Grafana is in none of the package registries: the override leaves it out (profile `grafana`).
# The images are built once; an image already present is kept (FORCE=1 rebuilds them).
#
# Settings (environment):
#   DOCKER          docker client to run                     default: docker
#   VGAIFOSO_LOCAL_PREFIX  repository prefix of the images   default: vgaifoso-local
#   SUITE           Debian release of the base               default: bookworm (python3.11, like python:3.11-slim-bookworm)
#   DEBIAN_MIRROR   mirror for debootstrap and apt           default: the first Debian mirror in apt's sources
#   BUILD_NETWORK   network of the RUN steps (apt-get)       default: host (a bridge without NAT reaches nothing)
#   FORCE=1         rebuild images that already exist
# Needs root (debootstrap) and the debootstrap package.
set -euo pipefail

DOCKER=${DOCKER:-docker}
PREFIX=${VGAIFOSO_LOCAL_PREFIX:-vgaifoso-local}
SUITE=${SUITE:-bookworm}
BUILD_NETWORK=${BUILD_NETWORK:-host}
FORCE=${FORCE:-0}

debian_mirror() {
    # one-line (`deb URL suite ...`) and deb822 (`URIs: URL`) sources; the first plain Debian archive
    local files=(/etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources)
    { grep -h -E '^\s*deb\s' "${files[@]}" 2>/dev/null | awk '{for (i = 2; i <= NF; i++) if ($i ~ /^https?:/) {print $i; break}}'
      grep -h -E '^\s*URIs:' "${files[@]}" 2>/dev/null | awk '{print $2}'; } \
        | grep -E '/debian/?$' | head -n 1 || true
}
MIRROR=${DEBIAN_MIRROR:-$(debian_mirror)}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
MIRROR=${MIRROR%/}
SECURITY=${DEBIAN_SECURITY_MIRROR:-${MIRROR}-security}

BASE=$PREFIX/debian:$SUITE
PYTHON_BASE=$PREFIX/python:3.11-$SUITE

have() { [ "$FORCE" != 1 ] && "$DOCKER" image inspect "$1" >/dev/null 2>&1; }

build() {  # build TAG: a Dockerfile on stdin, no build context
    local tag=$1
    if have "$tag"; then echo "local-images: $tag present"; return; fi
    echo "local-images: building $tag"
    "$DOCKER" build --network "$BUILD_NETWORK" --pull=false -t "$tag" - >&2
}

if have "$BASE"; then
    echo "local-images: $BASE present"
else
    command -v debootstrap >/dev/null || { echo "local-images: debootstrap is not installed (apt-get install debootstrap)" >&2; exit 1; }
    root=$(mktemp -d)
    trap 'rm -rf "$root"' EXIT
    echo "local-images: debootstrap $SUITE from $MIRROR"
    debootstrap --variant=minbase --include=ca-certificates "$SUITE" "$root/rootfs" "$MIRROR" >&2
    printf 'deb %s %s main\ndeb %s %s-updates main\ndeb %s %s-security main\n' \
        "$MIRROR" "$SUITE" "$MIRROR" "$SUITE" "$SECURITY" "$SUITE" > "$root/rootfs/etc/apt/sources.list"
    # what Docker's Debian images leave out: the package cache and lists, docs
    rm -rf "$root"/rootfs/var/cache/apt/archives/*.deb "$root"/rootfs/var/lib/apt/lists/* "$root"/rootfs/usr/share/doc/*
    tar -C "$root/rootfs" --numeric-owner -c . | "$DOCKER" import --change 'CMD ["bash"]' - "$BASE" >&2
    rm -rf "$root"
    trap - EXIT
fi

APT='apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends'
CLEAN='rm -rf /var/lib/apt/lists/*'

# The BASE_IMAGE (and PIP_IMAGE) of deploy/Dockerfile: Python 3.11 with pip, like python:3.11-slim-bookworm.
build "$PYTHON_BASE" <<EOF
FROM $BASE
RUN $APT python3.11 python3-pip python3-venv && $CLEAN \
    && ln -sf /usr/bin/python3 /usr/local/bin/python
EOF

# docker-compose.yml runs `sh -c "exec redis-server ..."` as user redis (Debian's package makes it) in /data.
build "$PREFIX/redis:$SUITE" <<EOF
FROM $BASE
RUN $APT redis-server && $CLEAN \
    && mkdir -p /data && chown redis:redis /data
WORKDIR /data
USER redis
CMD ["redis-server"]
EOF

# The exporter reads REDIS_ADDR and REDIS_PASSWORD from its environment, like the upstream image.
build "$PREFIX/redis-exporter:$SUITE" <<EOF
FROM $BASE
RUN $APT prometheus-redis-exporter wget && $CLEAN
USER nobody
ENTRYPOINT ["/usr/bin/prometheus-redis-exporter"]
EOF

# docker-compose.yml gives the flags; /prometheus is the storage volume, written by nobody as upstream.
build "$PREFIX/prometheus:$SUITE" <<EOF
FROM $BASE
RUN $APT prometheus wget && $CLEAN \
    && mkdir -p /prometheus && chown nobody:nogroup /prometheus
WORKDIR /prometheus
USER nobody
ENTRYPOINT ["/usr/bin/prometheus"]
EOF

echo "local-images: done ($BASE, $PYTHON_BASE, $PREFIX/{redis,redis-exporter,prometheus}:$SUITE)"
