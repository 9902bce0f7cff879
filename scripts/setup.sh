#!/usr/bin/env bash
# Create or refresh the project's virtual environment at <repo>/.venv.
#
# - installs kf_estimator (editable) with its runtime dependencies,
# - on a machine without a system ROS 2, the ROS 2 Jazzy-era wheels (rclpy 9.x + Fast DDS),
# - the test tools and the independent oracles (pytest, hypothesis, pykalman, filterpy),
# - colcon (for the ament layout test).
# Idempotent: when nothing it depends on changed since the last run it returns at once.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
stamp="$venv/.kf_estimator-setup"

ros_wheels=(
  "ros-rclpy[fastrtps]" ros-std-msgs ros-sensor-msgs ros-geometry-msgs
  ros-diagnostic-msgs ros-std-srvs ros-rosgraph-msgs ros-nav-msgs
  ros-lifecycle-msgs ros-rcl-interfaces
)
test_tools=(pytest pytest-timeout hypothesis pykalman filterpy ruff colcon-common-extensions colcon-ros)

# A system ROS 2 is one whose rclpy the system python imports (after sourcing /opt/ros/*/setup.bash).
system_ros=0
if [ -n "${ROS_DISTRO:-}" ] && python3 -c "import rclpy" >/dev/null 2>&1; then
  system_ros=1
fi

want="$(cat "$root/setup.py" "$root/scripts/setup.sh" | sha256sum | cut -d' ' -f1)-ros$system_ros"
if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi

echo "[setup] preparing $venv" >&2
if [ ! -x "$venv/bin/python" ]; then
  if [ "$system_ros" = 1 ]; then
    python3 -m venv --system-site-packages "$venv"   # see the system rclpy
  else
    python3 -m venv "$venv"
  fi
fi
pip=("$venv/bin/python" -m pip --disable-pip-version-check -q)
"${pip[@]}" install --upgrade pip setuptools wheel >&2
if [ "$system_ros" = 0 ]; then
  "${pip[@]}" install "${ros_wheels[@]}" >&2
fi
"${pip[@]}" install "${test_tools[@]}" >&2
"${pip[@]}" install -e "$root" >&2
echo "$want" > "$stamp"
echo "[setup] done" >&2
