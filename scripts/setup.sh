#!/usr/bin/env bash
# Sets up evland3d in ./.venv from a fresh clone: system libraries Open3D needs,
# a Python 3.11 virtual environment, the package with its test extra.
# Safe to run again: each step is skipped or quick when already done.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || ! ldconfig -p 2>/dev/null | grep -q 'libgomp.so.1'; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "setup: installing libusb-1.0-0 and libgomp1 (needed by Open3D)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
  else
    echo "setup: Open3D needs libusb-1.0-0 and libgomp1; install them (e.g. sudo apt-get install libusb-1.0-0 libgomp1)" >&2
  fi
fi

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for c in python3.11 python3; do command -v "$c" >/dev/null 2>&1 && PY=$c && break; done
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip 2>&1 | grep -v '^WARNING: Location' || true
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[test]' 2>&1 | grep -v '^WARNING: Location' || true
.venv/bin/python -c "import open3d, evland3d" || { echo "setup: the installation is broken" >&2; exit 1; }
echo "setup: ready (.venv)"
