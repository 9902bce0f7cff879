"""Shared fixtures of the ROS tests: an isolated ROS context per test, bounded spinning, test bags.

Isolation: before anything initialises ROS, this process gets its own ROS_DOMAIN_ID (from
its pid, so parallel pytest processes / workers do not see each other) and discovery is
limited to this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST). Subprocesses inherit both.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pytest

os.environ["ROS_DOMAIN_ID"] = str(1 + (os.getpid() + int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)) % 100)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")

REPO = Path(__file__).resolve().parents[1]
TORQUE = "/robot_arm/motor_torque"
JOINTS = "/robot_arm/joint_states"


@pytest.fixture
def ros_context() -> Iterator[object]:
    """A fresh, initialised rclpy Context for one test (shut down afterwards)."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        if ctx.ok():
            rclpy.shutdown(context=ctx)


@pytest.fixture
def executor(ros_context: object) -> Iterator[object]:
    """A SingleThreadedExecutor on the test's context."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ros_context)
    try:
        yield ex
    finally:
        ex.shutdown(timeout_sec=1.0)


def spin_until(executor: object, condition: Callable[[], bool], timeout: float, step: float = 0.02) -> bool:
    """Spin ``executor`` until ``condition()`` holds or ``timeout`` seconds pass; returns condition()."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=step)
    return condition()


def spin_for(executor: object, seconds: float) -> None:
    """Spin ``executor`` for ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)


def simulate_linsys2(N: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, object]:
    """(u (N, 1), y (N, 1), model): the default model driven by a multisine-plus-square torque
    with its own innovations noise (known-truth data at Ts = 5 ms)."""
    from kf_estimator.model.model_file import load_model

    model = load_model(REPO / "config/models/seed000_linsys2.yaml")
    rng = np.random.default_rng(seed)
    t = np.arange(N) * model.Ts
    u = 0.02 * np.sin(2 * np.pi * 1.3 * t) + 0.01 * np.sign(np.sin(2 * np.pi * 0.4 * t)) \
        + 0.005 * rng.standard_normal(N)
    e = rng.standard_normal(N) * np.sqrt(model.noise_variance[0, 0])
    x = np.zeros(model.n)
    y = np.empty(N)
    for k in range(N):
        y[k] = model.C[0] @ x + model.D[0, 0] * u[k] + e[k]
        x = model.A @ x + model.B[:, 0] * u[k] + model.K[:, 0] * e[k]
    return u.reshape(N, 1), y.reshape(N, 1), model


def write_arm_bag(path: Path, u: np.ndarray, y: np.ndarray, Ts: float, t0: float = 100.0,
                  storage: str = "sqlite3", order: list[tuple[int, int]] | None = None) -> int:
    """Write a robot-arm bag: WrenchStamped torque (u) and JointState velocity[0] (y) at t0 + k Ts.

    ``order``: (topic 0 = torque / 1 = joints, sample k) in the order to write them (log time =
    write order); default: sample by sample, torque first. Returns the number of messages.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.LATEST)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Wrench, WrenchStamped, Vector3 = T["geometry_msgs/msg/Wrench"], T["geometry_msgs/msg/WrenchStamped"], \
        T["geometry_msgs/msg/Vector3"]
    JointState = T["sensor_msgs/msg/JointState"]
    N = len(y)
    order = order or [(i, k) for k in range(N) for i in (0, 1)]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    base = int(round(t0 * 1e9))
    step = int(round(Ts * 1e9))
    with Writer(path, version=8, storage_plugin=plugin) as w:
        c_u = w.add_connection(TORQUE, WrenchStamped.__msgtype__, typestore=ts)
        c_y = w.add_connection(JOINTS, JointState.__msgtype__, typestore=ts)
        for n, (i, k) in enumerate(order):
            stamp = base + k * step
            header = Header(stamp=Time(sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000), frame_id="arm")
            if i == 0:
                msg = WrenchStamped(header=header, wrench=Wrench(force=Vector3(x=0.0, y=0.0, z=0.0),
                                                                  torque=Vector3(x=0.0, y=0.0, z=float(u[k, 0]))))
                w.write(c_u, base + n * step // 2, ts.serialize_cdr(msg, msg.__msgtype__))
            else:
                msg = JointState(header=header, name=["motor"], position=np.zeros(1),
                                 velocity=np.array([float(y[k, 0])]), effort=np.zeros(0))
                w.write(c_y, base + n * step // 2, ts.serialize_cdr(msg, msg.__msgtype__))
    return len(order)
