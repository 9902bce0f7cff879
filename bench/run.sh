#!/usr/bin/env bash
# The benchmark suite: bash bench/run.sh [--only filters,ident,replay,nodes,memory] [--repeats N] [--filter-repeats N]
# Sets up <repo>/.venv-bench (bench/setup.sh) if needed, then runs bench/run_all.py, which writes
# bench/out/results.json and bench/out/results.md (and copies the full run's table to bench/RESULTS.md).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p "$root/bench/out"
if ! bash "$root/bench/setup.sh" > "$root/bench/out/setup.log" 2>&1; then
  tail -20 "$root/bench/out/setup.log" >&2
  echo "bench/setup.sh failed (full log: bench/out/setup.log)" >&2
  exit 1
fi
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MPLBACKEND=Agg
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
cd "$root/bench"
exec "$root/.venv-bench/bin/python" run_all.py "$@"
