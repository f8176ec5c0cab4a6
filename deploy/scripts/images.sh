#!/usr/bin/env bash
# Builds the deployment images from a fresh machine (no registry needed):
#   safepicking-base:bookworm     debootstrap'd Debian (base-image.sh, once)
#   safepicking-runtime:latest    the safepicking binary + the libtorch it loads
#   safepicking-prometheus:latest Debian's Prometheus on the runtime image
# Usage: deploy/scripts/images.sh [BINARY]   (default target/debug/safepicking;
# `make images` builds it first). Idempotent: unchanged inputs hit Docker's
# build cache. Installs Debian's prometheus package on the host when missing
# (its binary is copied into the image).
set -euo pipefail
cd "$(dirname "$0")/../.."
BIN=${1:-target/debug/safepicking}
CTX=.cache/deploy/context
[ -x "$BIN" ] || { echo "no binary at $BIN (make build)" >&2; exit 1; }

deploy/scripts/base-image.sh

if ! [ -x /usr/bin/prometheus ]; then
    echo "installing prometheus (Debian package, for its binary)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q prometheus >/dev/null
fi

# docker build TAG DIR, its output shown only when it fails.
build() {
    if ! docker build -t "$1" "$2" >"$2.log" 2>&1; then
        cat "$2.log" >&2
        echo "building $1 failed" >&2
        exit 1
    fi
}

rm -rf "$CTX" && mkdir -p "$CTX/runtime/lib" "$CTX/prometheus"
# The shared libraries the binary loads that the base image lacks: those of
# the libtorch it was linked against (ldd is transitive).
ldd "$BIN" | awk '/=> \// {print $3}' | while read -r lib; do
    case "$lib" in
        /lib/*|/usr/lib/*) ;;
        *) cp -L "$lib" "$CTX/runtime/lib/" ;;
    esac
done
if ldd "$BIN" | grep -q "not found"; then
    ldd "$BIN" | grep "not found" >&2
    echo "$BIN needs libraries that are not installed" >&2
    exit 1
fi
# No debug information in the image (a third of the binary's size).
objcopy --strip-debug "$BIN" "$CTX/runtime/safepicking"
cp deploy/Dockerfile.runtime "$CTX/runtime/Dockerfile"
echo "runtime image: $(du -sh "$CTX/runtime" | cut -f1) of binary and libraries"
build safepicking-runtime:latest "$CTX/runtime"

cp /usr/bin/prometheus "$CTX/prometheus/prometheus"
cp deploy/Dockerfile.prometheus "$CTX/prometheus/Dockerfile"
build safepicking-prometheus:latest "$CTX/prometheus"
rm -rf "$CTX"
docker image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep '^safepicking-'
