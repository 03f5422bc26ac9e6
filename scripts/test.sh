#!/usr/bin/env bash
# The whole test suite from a fresh machine: installs the package with its test and
# benchmark extras, Debian's Chromium for the browser tests and Debian's PostgreSQL server
# for the store's tests on PostgreSQL (they run a throwaway cluster of their own,
# tests/postgres.py), then runs ruff and pytest.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bash scripts/setup.sh test,bench
missing=()
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
# Debian keeps the server's programs off PATH, in /usr/lib/postgresql/<version>/bin.
compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null || missing+=(postgresql)
if [ "${#missing[@]}" -gt 0 ]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi
.venv/bin/ruff check .
if [ "$#" -gt 0 ]; then
  .venv/bin/python -m pytest "$@"
  exit
fi
# The whole suite in two runs. First, one at a time, the tests that compute hard or
# measure the loop (the tick, simulations, benchmarks, the browser tests): beside each
# other they would starve the rig's loop of this machine's two cores. Then the server's
# tests, two at a time (pytest-xdist): they mostly wait on real time (walking, trials,
# a restart) and share the cores without starving each other. Both always run.
status=0
.venv/bin/python -m pytest --ignore=tests/server || status=$?
.venv/bin/python -m pytest -n 2 tests/server || status=$?
exit "$status"
