#!/usr/bin/env bash
# Creates .venv and installs exoworlds into it with the given extras (e.g. "test,bench").
# Sourced by run.sh and test.sh so a fresh machine needs nothing else.
set -euo pipefail
extras="${1:-}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ ! -x "$root/.venv/bin/python" ]; then
  python3 -m venv "$root/.venv"
fi
spec="$root"
[ -n "$extras" ] && spec="$root[$extras]"
# uv resolves and downloads in parallel: the test extras install in about 20 s, where
# pip took two minutes on this 2-core machine (the same versions either way).
if [ ! -x "$root/.venv/bin/uv" ]; then
  "$root/.venv/bin/python" -m pip install --quiet --disable-pip-version-check uv
fi
"$root/.venv/bin/uv" pip install --quiet --python "$root/.venv/bin/python" -e "$spec"
# Compile the rig's tick kernel and the heartbeat into numba's cache now (a minute on this
# 2-core machine), so the first server start does not spend it.
"$root/.venv/bin/python" -c "from exo_core.rig.rig import Rig; Rig(); from app.server.rig_process.heartbeat import compile_loop; compile_loop()"
