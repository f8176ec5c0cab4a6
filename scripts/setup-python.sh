#!/usr/bin/env bash
# The Python client's environment: a project-local virtualenv .venv-py with
# grpcio, grpcio-tools, numpy and kubernetes-validate (deploy/tests), and the gRPC stubs generated from
# proto/*.proto into python/safepicking_client/_proto (not committed, so they
# always match the .proto files). Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-py
PKGS=(grpcio==1.68.1 grpcio-tools==1.68.1 "numpy>=1.26,<3" kubernetes-validate==1.37.0)
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c 'import grpc, grpc_tools, numpy, kubernetes_validate' 2>/dev/null ||
   [ "$("$VENV/bin/python" -c 'import grpc; print(grpc.__version__)')" != "1.68.1" ]; then
    echo "installing the Python client's packages into $VENV (once)" >&2
    "$VENV/bin/pip" install --quiet --disable-pip-version-check "${PKGS[@]}"
fi
OUT=python/safepicking_client/_proto
STAMP="$OUT/.stamp"
if [ ! -f "$STAMP" ] || [ proto/replay.proto -nt "$STAMP" ] || [ proto/policy.proto -nt "$STAMP" ]; then
    mkdir -p "$OUT"
    "$VENV/bin/python" -m grpc_tools.protoc -Iproto --python_out="$OUT" \
        --grpc_python_out="$OUT" proto/replay.proto proto/policy.proto
    # protoc writes top-level imports; inside a package they must be relative.
    sed -i -E 's/^import (replay|policy)_pb2 as/from . import \1_pb2 as/' "$OUT"/*_pb2*.py
    touch "$OUT/__init__.py" "$STAMP"
fi
echo "Python client: $VENV, stubs in $OUT"
