#!/usr/bin/env bash
# Installs everything flat_ros needs on a fresh Debian/Ubuntu machine, and does nothing when it is all there:
# the Debian package open3d links against, a Python 3.11 virtual environment in .venv, the pinned requirements
# and the package itself in editable mode. A stamp file records the requirements hash so reruns are instant.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${FLAT_ROS_VENV:-.venv}
PYTHON=${PYTHON:-python3.11}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = "0" ]; then
    echo "[setup] installing Debian package libusb-1.0-0 (needed by open3d)"
    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1) || (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null)
  else
    echo "[setup] open3d needs the Debian package libusb-1.0-0: run 'sudo apt-get install libusb-1.0-0'" >&2
    exit 1
  fi
fi

if ! command -v "$PYTHON" >/dev/null 2>&1; then
  echo "[setup] $PYTHON not found: install Python 3.11 (Debian: apt-get install python3.11 python3.11-venv)" >&2
  exit 1
fi
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating virtual environment $VENV"
  "$PYTHON" -m venv "$VENV"
fi
# pip on this kind of machine warns about every mirror folder it skips; keep its real messages only.
pip_install() {
  "$VENV/bin/python" -m pip install -q "$@" 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }
}
STAMP="$VENV/.flat_ros_requirements"
WANT=$(cat requirements.txt requirements-dev.txt setup.py | sha256sum | cut -d' ' -f1)
if [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; then
  echo "[setup] installing pinned requirements into $VENV (first run takes a few minutes)"
  pip_install --upgrade pip setuptools wheel
  # torch first and pinned, so that no other package can pull a CUDA build.
  pip_install "torch==2.13.0"
  pip_install -r requirements.txt -r requirements-dev.txt
  pip_install --no-deps -e .
  echo "$WANT" > "$STAMP"
fi
