"""The ament layout: colcon builds the package as ros.ament_python, ``kalman_node`` is found the way
``ros2 run`` finds it (get_package_prefix + lib/kf_estimator/<exe>) and runs from the install space
with ``--ros-args --params-file`` against a bag replayed by bag_player, publishing predictions."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import JOINTS, REPO, simulate_linsys2, spin_until, write_arm_bag

EXECUTABLES = ("kalman_node", "ekf_node", "ukf_node", "pf_node", "bag_player", "bag_recorder", "replay")
COLCON = Path(sys.executable).with_name("colcon")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """A colcon workspace with a copy of the package in src/, built (install/ and build/ in it)."""
    if not COLCON.exists():
        pytest.skip(f"colcon is not installed next to {sys.executable} (scripts/setup.sh installs it)")
    ws = tmp_path_factory.mktemp("ws")
    shutil.copytree(REPO, ws / "src" / "kf_estimator", ignore=shutil.ignore_patterns(
        ".venv*", ".git", "build", "install", "log", "test", "bench", "__pycache__", "*.egg-info", "bags", "results"))
    proc = subprocess.run([str(COLCON), "build", "--base-paths", "src", "--event-handlers", "console_direct-"],
                          cwd=ws, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return ws


def test_colcon_sees_an_ament_python_package(workspace):
    proc = subprocess.run([str(COLCON), "list", "--base-paths", "src"], cwd=workspace, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    name, path, kind = proc.stdout.strip().split("\t")
    assert (name, kind) == ("kf_estimator", "(ros.ament_python)"), proc.stdout


def test_ros2_run_finds_kalman_node_and_it_runs_on_a_bag(workspace, tmp_path, monkeypatch, ros_context, executor):
    import rclpy
    from ament_index_python.packages import get_package_prefix
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    prefix_dir = workspace / "install" / "kf_estimator"
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix_dir))
    prefix = Path(get_package_prefix("kf_estimator"))
    assert prefix == prefix_dir
    for exe in EXECUTABLES:
        path = prefix / "lib" / "kf_estimator" / exe
        assert path.is_file() and os.access(path, os.X_OK), path
    assert (prefix / "share/kf_estimator/config/models/robot_arm_demo.yaml").is_file()
    assert (prefix / "share/kf_estimator/config/kalman_node.yaml").is_file()

    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix_dir),
               PYTHONPATH=os.pathsep.join([str(p) for p in (prefix_dir / "lib").glob("python3*/site-packages")]))
    where = subprocess.run([sys.executable, "-c", "import kf_estimator; print(kf_estimator.__file__)"], env=env,
                           cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert where.stdout.strip().startswith(str(prefix_dir)), where   # the installed copy, not the source tree

    u, y, _ = simulate_linsys2(100, seed=21)
    bag = tmp_path / "bag"
    write_arm_bag(bag, u, y, 0.005)
    params = tmp_path / "params.yaml"
    params.write_text((prefix / "share/kf_estimator/config/kalman_node.yaml").read_text()
                      .replace("qos: sensor_data", "qos: reliable").replace("qos_depth: 100", "qos_depth: 0")
                      .replace("flush_timeout: 0.5", "flush_timeout: 1.0"))
    got: list[float] = []
    peer = rclpy.create_node("layout_peer", context=ros_context)
    executor.add_node(peer)
    sub = peer.create_subscription(JointState, "/kalman_node/predicted/joint_states_velocity_0",
                             lambda m: got.append(m.velocity[0]),
                             QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
    node = subprocess.Popen([str(prefix / "lib/kf_estimator/kalman_node"), "--ros-args", "--params-file", str(params)],
                            env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:   # the peer must be matched with the node's publisher before the bag plays
        assert spin_until(executor, lambda: sub.get_publisher_count() > 0 or node.poll() is not None, 60.0)
        assert node.poll() is None, node.communicate()[1]
        play = subprocess.run([str(prefix / "lib/kf_estimator/bag_player"), str(bag), "--rate", "0", "-w", "1"],
                              env=env, cwd=tmp_path, capture_output=True, text=True, timeout=90)
        assert play.returncode == 0, play.stderr
        assert f"{JOINTS}: 100" in play.stdout
        assert spin_until(executor, lambda: len(got) >= 100, 30.0), f"{len(got)} predictions"
    finally:
        node.send_signal(signal.SIGINT)
        out, err = node.communicate(timeout=20)
    assert node.returncode == 0, err
    assert "received=200 processed=200 late=0 rejected=0" in err, err
    from kf_estimator.estimators.factory import build_estimator
    from kf_estimator.estimators.multirate import run
    from kf_estimator.model.model_file import load_model

    tr = run(build_estimator("kalman", load_model(REPO / "config/models/robot_arm_demo.yaml")), u, y)
    np.testing.assert_allclose(got, tr.y_pred[:, 0], rtol=0, atol=1e-12)
