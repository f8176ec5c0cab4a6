#!/usr/bin/env bash
# Makes the local base image `safepicking-base:bookworm` (no registry can be
# reached, so nothing is pulled): a minimal Debian bookworm made with
# debootstrap into .cache/deploy/rootfs and turned into an image with
# `docker import`. Idempotent: does nothing when the image exists
# (REBUILD=1 makes it again). Installs debootstrap from Debian when missing.
set -euo pipefail
cd "$(dirname "$0")/../.."

IMAGE=${BASE_IMAGE:-safepicking-base:bookworm}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
ROOT=.cache/deploy/rootfs

if [ "${REBUILD:-0}" != 1 ] && docker image inspect "$IMAGE" >/dev/null 2>&1; then
    echo "base image $IMAGE exists"
    exit 0
fi

if ! command -v debootstrap >/dev/null 2>&1; then
    echo "installing debootstrap (Debian package)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap >/dev/null
fi

rm -rf "$ROOT" "$ROOT.tmp"
mkdir -p "$(dirname "$ROOT")"
echo "debootstrap bookworm (minbase) into $ROOT from $MIRROR"
# libgomp1: libtorch's OpenMP; ca-certificates: TLS to services.
debootstrap --variant=minbase --include=ca-certificates,libgomp1 \
    bookworm "$ROOT.tmp" "$MIRROR" >.cache/deploy/debootstrap.log 2>&1 || {
    tail -20 .cache/deploy/debootstrap.log >&2
    echo "debootstrap failed (log: .cache/deploy/debootstrap.log)" >&2
    exit 1
}
# Smaller: no apt lists, caches, docs or manuals in the image.
rm -rf "$ROOT.tmp"/var/cache/apt/archives/*.deb "$ROOT.tmp"/var/lib/apt/lists/* \
    "$ROOT.tmp"/usr/share/doc/* "$ROOT.tmp"/usr/share/man/* "$ROOT.tmp"/usr/share/locale/*
mv "$ROOT.tmp" "$ROOT"
echo "importing $IMAGE"
tar -C "$ROOT" -c . | docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["/bin/bash"]' - "$IMAGE" >/dev/null
rm -rf "$ROOT"
docker image ls "$IMAGE"
