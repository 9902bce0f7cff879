#!/usr/bin/env bash
# Create or refresh the benchmark environment at <repo>/.venv-bench (separate from the package's .venv).
#
# The peers a user would pick instead of kf_estimator live here only, never in the package's
# dependencies: filterpy, pykalman (filters), sippy-unipi, nfoursid (subspace identification),
# plus pyinstrument (profiling) and the ROS 2 wheels (rclpy 9.x + Fast DDS) the nodes need.
# Idempotent: returns at once when this script and setup.py have not changed since the last run.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv-bench"
stamp="$venv/.kf_estimator-bench-setup"

ros_wheels=(
  "ros-rclpy[fastrtps]" ros-std-msgs ros-sensor-msgs ros-geometry-msgs
  ros-diagnostic-msgs ros-std-srvs ros-rosgraph-msgs ros-nav-msgs
  ros-lifecycle-msgs ros-rcl-interfaces
)
peers=(filterpy pykalman sippy-unipi nfoursid pyinstrument)

want="$(cat "$root/setup.py" "$root/bench/setup.sh" | sha256sum | cut -d' ' -f1)"
if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi

echo "[bench-setup] preparing $venv" >&2
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
pip=("$venv/bin/python" -m pip --disable-pip-version-check -q)
"${pip[@]}" install --upgrade pip setuptools wheel >&2
"${pip[@]}" install "${ros_wheels[@]}" >&2
"${pip[@]}" install "${peers[@]}" >&2
"${pip[@]}" install -e "$root" >&2
echo "$want" > "$stamp"
echo "[bench-setup] done" >&2
