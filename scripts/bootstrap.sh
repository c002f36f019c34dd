#!/usr/bin/env bash
# Idempotent set-up of a fresh machine: Debian libs, a .venv, the report's three.js, the CPU torch build when no torch
# exists, the project.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}

# open3d needs libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "[bootstrap] installing libusb-1.0-0 (open3d)"
        (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1) || (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null)
    else
        echo "[bootstrap] WARNING: libusb-1.0 missing and not root; install libusb-1.0-0 for open3d" >&2
    fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
# three.js for the report's 3D viewer, into $VENV/share/surfacesplat/three (pinned, checked; a warning when unavailable).
VENV="$VENV" bash scripts/fetch-three.sh
stamp="$VENV/.surfacesplat-installed"
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ] && [ "$stamp" -nt scripts/constraints.txt ]; then
    exit 0
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
# An unpinned torch would pull a multi-GB CUDA build: take the CPU build 2.13.0 when no torch is installed.
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
    echo "[bootstrap] installing torch==2.13.0 (CPU build)"
    "$VENV/bin/python" -m pip install -q "torch==2.13.0"
fi
echo "[bootstrap] installing the project (editable) and its dependencies (versions of scripts/constraints.txt)"
"$VENV/bin/python" -m pip install -q -c scripts/constraints.txt -e ".[test]"
touch "$stamp"
