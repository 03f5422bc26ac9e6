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
# The whole suite, two tests at a time (pytest-xdist; the tests driving Chromium one at
# a time beside the others, tests/conftest.py). The rig's loop runs at real-time priority
# and a late tick is counted, not a stop (README, "Timing"), so a busy machine slows the
# tests without failing them. The ten slowest are listed at the end.
exec .venv/bin/python -m pytest -n 2 --dist loadgroup --durations=10
