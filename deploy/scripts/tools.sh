#!/usr/bin/env bash
# The host tools the deploy/ tests use: promtool (Debian's prometheus
# package, whose Prometheus binary the images also copy). Idempotent; the
# Python side (kubernetes-validate) comes with scripts/setup-python.sh.
set -euo pipefail
if ! command -v promtool >/dev/null 2>&1; then
    echo "installing prometheus (Debian package: promtool and the server)" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q prometheus >/dev/null
fi
echo "promtool: $(promtool --version 2>&1 | head -1)"
