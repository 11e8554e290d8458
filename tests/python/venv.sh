#!/usr/bin/env bash
# Creates the Python peers' virtual environment in target/pyvenv once, with the
# pinned packages of tests/python/requirements.txt, and prints its python.
# Idempotent: re-installs only when the requirements file changed. Safe to run
# from concurrent tests (flock). Usage: tests/python/venv.sh
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
venv="${LODESTAR_PYVENV:-$root/target/pyvenv}"
req="$root/tests/python/requirements.txt"
mkdir -p "$(dirname "$venv")"
exec 9>"$venv.lock"
flock 9
stamp="$venv/.requirements.sha256"
want="$(sha256sum "$req" | cut -d' ' -f1)"
if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    python3 -m venv "$venv" >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req" >&2
    echo "$want" >"$stamp"
fi
echo "$venv/bin/python"
