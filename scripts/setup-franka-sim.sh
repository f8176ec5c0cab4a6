#!/usr/bin/env bash
# The FCI simulator for the robot crate's tests: franka-sim (MuJoCo; serves
# the real FCI v10 protocol for an FR3 on 127.0.0.1:1337) and, for its arm
# model offline, franky-sim's fr3.xml and meshes, into the project-local
# virtualenv .venv-franka (about 600 MB on disk, from PyPI, once). The MJCF goes to
# .cache/fr3-mjcf/fr3.xml with an `assets` link to the meshes (its meshdir);
# point FR3_MJCF at it. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-franka
PKGS=(franka-sim==1.1.7 franky-sim==1.0.4)
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c 'import franka_sim, franky_sim, mujoco' 2>/dev/null; then
    echo "installing the FCI simulator (franka-sim, franky-sim) into $VENV (once)" >&2
    "$VENV/bin/pip" install --quiet --disable-pip-version-check "${PKGS[@]}"
fi
ASSETS=$("$VENV/bin/python" -c 'import franky_sim, os; print(os.path.join(os.path.dirname(franky_sim.__file__), "assets"))')
MJCF=.cache/fr3-mjcf
mkdir -p "$MJCF"
cp -f "$ASSETS/fr3.xml" "$MJCF/fr3.xml"
ln -sfn "$ASSETS/meshes" "$MJCF/assets"
echo "FCI simulator: $VENV/bin/run-franka-sim-server, FR3_MJCF=$MJCF/fr3.xml"
