#!/usr/bin/env bash
# Installs PyTorch 2.11.0's libtorch (the 2.11.0+cu130 build, used on the CPU
# here) into the project-local virtualenv .venv for tch 0.24, and points the
# stable link .venv/libtorch at it (.cargo/config.toml sets LIBTORCH to that
# link). Idempotent: does nothing when the right version is already there.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv
TORCH_VERSION=2.11.0
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
SITE=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
if ! { [ -f "$SITE/torch/lib/libtorch_cpu.so" ] &&
       grep -qx "Version: $TORCH_VERSION" "$SITE"/torch-"$TORCH_VERSION".dist-info/METADATA 2>/dev/null; }; then
    echo "installing libtorch $TORCH_VERSION into $VENV (about 1.3 GB, once)" >&2
    "$VENV/bin/pip" install --quiet --disable-pip-version-check --no-deps \
        "torch==$TORCH_VERSION" nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85
fi
ln -sfn "$SITE/torch" "$VENV/libtorch"
echo "libtorch $TORCH_VERSION: $VENV/libtorch -> $SITE/torch"
