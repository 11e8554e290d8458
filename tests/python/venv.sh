#!/usr/bin/env bash
# Makes the tests' Python venv once: TARGET/pyvenv with tests/python/requirements.txt
# (exact pins) installed, and prints its python. Idempotent: a stamp holding the
# requirements' checksum says it is done; an flock keeps parallel tests from
# building it twice. Usage: tests/python/venv.sh TARGET_DIR
set -euo pipefail
target=${1:?usage: venv.sh TARGET_DIR}
here=$(cd "$(dirname "$0")" && pwd)
req="$here/requirements.txt"
venv="$target/pyvenv"
mkdir -p "$target"
exec 9>"$target/pyvenv.lock"
flock 9
sum=$(sha256sum "$req" | cut -d' ' -f1)
if [ "$(cat "$venv/.requirements.sha256" 2>/dev/null || true)" != "$sum" ]; then
    rm -rf "$venv"
    python3 -m venv "$venv" >&2
    "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$req" >&2
    echo "$sum" >"$venv/.requirements.sha256"
fi
echo "$venv/bin/python"
