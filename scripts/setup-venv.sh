#!/usr/bin/env bash
# Create .venv (Python 3.11) and install avail-torchrl with its test extra.
# torch is pinned first: an unpinned torch pulls a multi-GB CUDA build (see README).
# Idempotent: a second run only checks that everything is installed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
pip() { .venv/bin/python -m pip --disable-pip-version-check -q "$@" 2>&1 | grep -v "^WARNING: Location" || true; }
.venv/bin/python -c "import torch" 2>/dev/null || pip install "torch==2.13.0"
pip install -e ".[test]"
.venv/bin/python -c "import avail_torchrl, torchrl, mujoco" 
