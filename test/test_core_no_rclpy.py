"""The estimation core (everything but kf_estimator.nodes / kf_estimator.tools) runs without rclpy."""
from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import kf_estimator

ROS_LAYERS = ("kf_estimator.nodes", "kf_estimator.tools")


def core_modules() -> list[str]:
    names = [m.name for m in pkgutil.walk_packages(kf_estimator.__path__, "kf_estimator.")]
    return sorted(n for n in names if not n.startswith(ROS_LAYERS))


def test_core_modules_exist() -> None:
    mods = core_modules()
    for required in ("kf_estimator.model.model_file", "kf_estimator.estimators.base", "kf_estimator.data.channels"):
        assert required in mods


def test_core_imports_with_rclpy_blocked() -> None:
    """Import every core module in a fresh interpreter where ``import rclpy`` raises ImportError."""
    code = (
        "import sys, importlib\n"
        "for blocked in ('rclpy', 'std_msgs', 'sensor_msgs', 'geometry_msgs', 'diagnostic_msgs', 'rosgraph_msgs'):\n"
        "    sys.modules[blocked] = None\n"
        f"mods = {core_modules()!r}\n"
        "for name in mods:\n"
        "    importlib.import_module(name)\n"
        "leaked = [m for m in sys.modules if m.split('.')[0] == 'rclpy' and sys.modules[m] is not None]\n"
        "assert not leaked, leaked\n"
        "print(len(mods))\n"
    )
    env_root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=env_root, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.strip().splitlines()[-1]) == len(core_modules())
