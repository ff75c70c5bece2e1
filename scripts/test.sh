#!/usr/bin/env bash
# Run the test suite: sets up .venv if needed (scripts/setup-venv.sh), then pytest.
# Arguments are passed to pytest, e.g. `bash scripts/test.sh -k spectral -x`.
# Exits with pytest's exit status.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="${VENV:-$ROOT/.venv}"

bash "$ROOT/scripts/setup-venv.sh"

# The machines this runs on have few cores shared by several processes: one thread each
# keeps the suite predictable (and is what the tests are sized for).
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
export MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"

exec "$VENV/bin/python" -m pytest -q "$@"
