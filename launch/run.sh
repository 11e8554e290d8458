#!/usr/bin/env bash
# The main job: set up, build, and run lodestar on its built-in default scenario.
# Until the multi-process pipeline lands this runs the most complete parts:
# the default world and its map (built once, kept in out/), a preview of a
# rendered frame, pose fixes along a synthetic pass (P3P-RANSAC with and
# without the prediction gate) and 200 closed-loop Monte Carlo flights (PKF,
# EKF, UKF, eq. 23 control).
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh
[ -f "$HOME/.cargo/env" ] && . "$HOME/.cargo/env"
mkdir -p out
lodestar=./target/release/lodestar
[ -f out/world/world.json ] || $lodestar world generate --seed 1 --out out/world
[ -f out/map.ldmap ] || $lodestar map build --world out/world --out out/map.ldmap --detector orb
$lodestar world preview --world out/world --x 2500 --y 600 --altitude 1400 --out out/world/preview.png
$lodestar demo --json out/demo.json
$lodestar montecarlo --runs 200 --seed 1 --plots out/montecarlo > out/montecarlo.json
echo "wrote out/world, out/map.ldmap, out/demo.json, out/montecarlo.json and PNG plots"
