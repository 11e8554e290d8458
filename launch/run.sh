#!/usr/bin/env bash
# The main job: set up, build, and run lodestar on its built-in default scenario.
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh
[ -f "$HOME/.cargo/env" ] && . "$HOME/.cargo/env"
mkdir -p out
./target/release/lodestar demo --json out/demo.json "$@"
