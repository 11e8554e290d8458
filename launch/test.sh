#!/usr/bin/env bash
# The test job: set up, build, then every test of the workspace (release
# profile, so the 100,000-problem solver tests take seconds), formatting and lints.
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh
[ -f "$HOME/.cargo/env" ] && . "$HOME/.cargo/env"
cargo test --release --workspace --locked
if cargo fmt --version >/dev/null 2>&1; then
    cargo fmt --all -- --check
fi
if cargo clippy --version >/dev/null 2>&1; then
    cargo clippy --release --workspace --all-targets --locked -- -D warnings
fi
