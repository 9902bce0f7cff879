#!/usr/bin/env bash
# Run the main job (sets the environment up first). Extra arguments go to the demo command.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup.sh"
cd "$root"
exec "$root/.venv/bin/python" -m kf_estimator.demo.main "$@"
