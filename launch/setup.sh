#!/usr/bin/env bash
# Installs what lodestar needs on Debian 12 and builds it. Idempotent: a
# package or toolchain already present is left alone.
set -euo pipefail
cd "$(dirname "$0")/.."

# System packages: OpenCV 4.6 and clang/libclang for the opencv crate's bindings,
# GDAL for GeoTIFF rasters, DejaVu Sans for the text of the PNG plots.
packages=(build-essential pkg-config clang libclang-dev libopencv-dev libgdal-dev fonts-dejavu-core)
missing=()
for p in "${packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "setup: installing ${missing[*]}"
    sudo=""
    [ "$(id -u)" -ne 0 ] && sudo=sudo
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# Rust: Debian 12's rustc is too old for the dependencies; use rustup's stable,
# with rustfmt and clippy (the test job runs both).
required_rust="1.89" # the workspace's rust-version (Cargo.toml)
if ! command -v cargo >/dev/null 2>&1 && [ -f "$HOME/.cargo/env" ]; then
    . "$HOME/.cargo/env"
fi
if ! command -v cargo >/dev/null 2>&1; then
    echo "setup: installing Rust with rustup"
    command -v curl >/dev/null 2>&1 || { sudo=""; [ "$(id -u)" -ne 0 ] && sudo=sudo; $sudo apt-get install -y -qq curl ca-certificates; }
    curl --proto '=https' --tlsv1.2 -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal --component rustfmt,clippy
    . "$HOME/.cargo/env"
fi
have_rust=$(cargo --version | sed -E 's/^cargo ([0-9]+\.[0-9]+).*/\1/')
if [ "$(printf '%s\n%s\n' "$required_rust" "$have_rust" | sort -V | head -n 1)" != "$required_rust" ]; then
    if command -v rustup >/dev/null 2>&1; then
        echo "setup: cargo $have_rust is older than $required_rust; updating the stable toolchain with rustup"
        rustup update stable
        rustup default stable
    else
        echo "setup: cargo $have_rust is older than the $required_rust this workspace needs, and it is not rustup's." >&2
        echo "setup: remove it from PATH (Debian: apt-get remove cargo rustc) and run this script again to get rustup's stable, or install Rust $required_rust or newer yourself." >&2
        exit 1
    fi
fi
# rustfmt and clippy, where the toolchain is rustup's and lacks them.
if command -v rustup >/dev/null 2>&1; then
    for c in rustfmt clippy; do
        rustup component list --installed 2>/dev/null | grep -q "^$c" || { echo "setup: adding $c"; rustup component add "$c"; }
    done
fi

cargo build --release --workspace --locked
