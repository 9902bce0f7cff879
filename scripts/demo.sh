#!/usr/bin/env bash
# Run the main job (sets the environment up first). Extra arguments go to the demo command.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup.sh"
cd "$root"
# Small-matrix BLAS is far faster single-threaded (and the suite runs processes side by side).
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec "$root/.venv/bin/python" -m kf_estimator.demo.main "$@"
