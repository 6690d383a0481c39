#!/usr/bin/env bash
# Set up, then run the whole test suite (this is what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# MAVProxy, only as a MAVLink router for tests/test_mavproxy_router.py: its GUI
# dependencies (opencv-python, vtk) are not needed with --default-modules= and would
# clash with opencv-python-headless, so it is installed without them.
.venv/bin/python -m pip install -q --disable-pip-version-check --no-deps "MAVProxy==1.8.75" pynmeagps defusedxml \
  2>&1 | grep -v '^WARNING: Location' || true
# Headless Chromium renders the HTML report in tests/test_diagnostics.py (it fails
# instead of skipping when CI is set and chromium is missing).
if ! command -v chromium >/dev/null 2>&1; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi
# Lint, format and type gates: a finding fails the run before any test does (pyproject.toml configures them).
.venv/bin/ruff check evland3d tests scripts
.venv/bin/ruff format --check evland3d tests scripts
.venv/bin/mypy
# One pytest worker per core (pytest-xdist): the suite took 10 min on 2 cores in one process, 5.3 min in two.
# EVLAND3D_TEST_WORKERS=0 runs it in this process (a debugger, -x on the first failure in order).
exec .venv/bin/python -m pytest -n "${EVLAND3D_TEST_WORKERS:-auto}" "$@"
