#!/usr/bin/env bash
# Quickstart: set everything up, then fly the built-in default: a simulated landing in the
# warehouse scene (search, commit, descent), and the site search on the sample recording.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/evland3d simulate warehouse --seed 0 --out runs/quickstart_sim
.venv/bin/evland3d process sample_clouds/floor_boxes_tum --out runs/quickstart --no-progress
echo "landing: runs/quickstart_sim/landing.json   decision: runs/quickstart/decision.json"
