#!/usr/bin/env bash
# Makes the tests' Python venv once: target/pyvenv with tests/python/requirements.txt
# installed. Idempotent: a venv whose recorded requirements match is reused. Prints the
# venv's python on its last line of stdout. Concurrent callers wait on a lock.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="${LODESTAR_PYVENV:-$repo/target/pyvenv}"
req="$here/requirements.txt"
mkdir -p "$(dirname "$venv")"
exec 9>"$venv.lock"
flock 9
if [ -x "$venv/bin/python" ] && cmp -s "$req" "$venv/requirements.installed"; then
    echo "$venv/bin/python"
    exit 0
fi
rm -rf "$venv"
python3 -m venv "$venv" >&2
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req" >&2
cp "$req" "$venv/requirements.installed"
echo "$venv/bin/python"
