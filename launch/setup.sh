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

# Rust: Debian 12's rustc is too old for the dependencies; use rustup's stable.
if ! command -v cargo >/dev/null 2>&1 && [ -f "$HOME/.cargo/env" ]; then
    . "$HOME/.cargo/env"
fi
if ! command -v cargo >/dev/null 2>&1; then
    echo "setup: installing Rust with rustup"
    command -v curl >/dev/null 2>&1 || { sudo=""; [ "$(id -u)" -ne 0 ] && sudo=sudo; $sudo apt-get install -y -qq curl ca-certificates; }
    curl --proto '=https' --tlsv1.2 -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal
    . "$HOME/.cargo/env"
fi

cargo build --release --workspace --locked
