#!/usr/bin/env bash
# Creates <repo>/.venv with the exact Gymnasium/MuJoCo versions the parity tests compare against.
# Idempotent: a venv whose gymnasium already imports at the pinned version is left alone, so
# the integration tests can call this on every run at almost no cost.
set -euo pipefail

GYM_VERSION="1.4.0"
MUJOCO_VERSION="3.17.0"

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="$VENV/bin/python"

if [ ! -x "$PY" ]; then
    python3 -m venv "$VENV" || { echo "setup-venv: python3 -m venv $VENV failed" >&2; exit 1; }
fi

# gymnasium's MuJoCo envs import imageio (the [mujoco] extra), so it is part of the check.
have="$("$PY" -c 'import imageio, gymnasium, mujoco; print(gymnasium.__version__, mujoco.__version__)' 2>/dev/null || true)"
if [ "$have" != "$GYM_VERSION $MUJOCO_VERSION" ]; then
    "$PY" -m pip install --quiet --disable-pip-version-check \
        "gymnasium[mujoco]==$GYM_VERSION" "mujoco==$MUJOCO_VERSION" numpy \
        || { echo "setup-venv: pip install into $VENV failed" >&2; exit 1; }
    have="$("$PY" -c 'import imageio, gymnasium, mujoco; print(gymnasium.__version__, mujoco.__version__)' 2>/dev/null || true)"
    if [ "$have" != "$GYM_VERSION $MUJOCO_VERSION" ]; then
        echo "setup-venv: after install got '$have', wanted '$GYM_VERSION $MUJOCO_VERSION'" >&2
        exit 1
    fi
fi
