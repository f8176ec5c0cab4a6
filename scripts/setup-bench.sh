#!/usr/bin/env bash
# The PyBullet anchor's environment (`make bench`): a project-local virtualenv
# .venv-bench with pybullet and numpy, for scripts/pybullet_anchor.py. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-bench
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c 'import pybullet, numpy' 2>/dev/null; then
    echo "installing pybullet and numpy into $VENV (once, about 100 MB)" >&2
    "$VENV/bin/pip" install --quiet --disable-pip-version-check pybullet==3.2.7 "numpy>=1.26,<3"
fi
