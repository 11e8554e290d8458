#!/usr/bin/env bash
# The test job: set up, build, then every test of the workspace (release
# profile, so the 100,000-problem solver tests take seconds), formatting and lints.
set -euo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh
[ -f "$HOME/.cargo/env" ] && . "$HOME/.cargo/env"
cargo test --release --workspace --locked
# Formatting and lints are part of the test: a missing tool is a failure, not a skip.
for tool in fmt clippy; do
    cargo "$tool" --version >/dev/null 2>&1 || {
        echo "test: cargo $tool is not installed (rustup component add ${tool/fmt/rustfmt})" >&2
        exit 1
    }
done
cargo fmt --all -- --check
cargo clippy --release --workspace --all-targets --locked -- -D warnings
