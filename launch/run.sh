#!/usr/bin/env bash
# The main job: set up, build, and fly the whole pipeline (five stage
# processes over iceoryx2) in realtime on the built-in default scenario for
# two minutes. The default world and its ORB map are built into out/ first if
# they are missing. Writes out/run/report.json, the PNG plots and trace.csv,
# and prints the per-stage latency table.
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh
[ -f "$HOME/.cargo/env" ] && . "$HOME/.cargo/env"
./target/release/lodestar run --duration 120 --out out/run
