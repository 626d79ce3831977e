#!/usr/bin/env bash
# The README's test command: bootstrap .venv (idempotent), then the whole pytest suite
# (every package's test/ and the cross-package tests/). Extra arguments go to pytest.
#   --quick   everything not marked slow (no run_cycle.sh runs, no benchmarks)
# The tests run on IBEV_TEST_WORKERS pytest-xdist workers (default: the cores, at most 4),
# a test file per worker at a time (module fixtures are built once); 1 runs them in this
# process. Every test holds ROS domains of its own, so the workers never meet.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash "$ROOT/scripts/setup.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export MPLBACKEND=Agg
workers="${IBEV_TEST_WORKERS:-$(n=$(nproc 2>/dev/null || echo 1); echo $(( n < 4 ? n : 4 )))}"
[[ "$workers" =~ ^[1-9][0-9]*$ ]] || { echo "test.sh: error: IBEV_TEST_WORKERS '$workers' is not accepted; accepted: an integer >= 1" >&2; exit 2; }
args=()
[ "$workers" -gt 1 ] && args+=(-n "$workers" --dist loadfile)
for a in "$@"; do
  if [ "$a" = --quick ]; then args+=(-m "not slow"); else args+=("$a"); fi
done
exec "$ROOT/.venv/bin/python" -m pytest -ra ${args[@]+"${args[@]}"}
