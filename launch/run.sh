#!/usr/bin/env bash
# The main job: set up, build, and run lodestar on its built-in default scenario.
# Until the multi-process pipeline lands this runs the two most complete
# parts: pose fixes along a synthetic pass (P3P-RANSAC with and without the
# prediction gate) and 200 closed-loop Monte Carlo flights (PKF, EKF, UKF,
# eq. 23 control), writing out/demo.json, out/montecarlo.json and PNG plots.
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh
[ -f "$HOME/.cargo/env" ] && . "$HOME/.cargo/env"
mkdir -p out
./target/release/lodestar demo --json out/demo.json
./target/release/lodestar montecarlo --runs 200 --seed 1 --plots out/montecarlo > out/montecarlo.json
echo "wrote out/demo.json, out/montecarlo.json and out/montecarlo/*.png"
