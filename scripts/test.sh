#!/usr/bin/env bash
# The README's test command: bootstrap .venv (idempotent), then the whole pytest suite
# (every package's test/ and the cross-package tests/). Extra arguments go to pytest.
#   --quick   everything not marked slow (no run_cycle.sh runs, no benchmarks)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash "$ROOT/scripts/setup.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export MPLBACKEND=Agg
args=()
for a in "$@"; do
  if [ "$a" = --quick ]; then args+=(-m "not slow"); else args+=("$a"); fi
done
exec "$ROOT/.venv/bin/python" -m pytest -ra ${args[@]+"${args[@]}"}
