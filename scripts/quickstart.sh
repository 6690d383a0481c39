#!/usr/bin/env bash
# Quickstart: set everything up, then run the main job on the built-in sample recording.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/evland3d process sample_clouds/floor_boxes_tum --out runs/quickstart
echo "decision: runs/quickstart/decision.json"
