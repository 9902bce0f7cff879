"""Shared fixtures of the ROS tests: an isolated ROS context per test, bounded spinning, test bags.

Isolation: before anything initialises ROS, this process gets its own ROS_DOMAIN_ID (from
its pid, so parallel pytest processes / workers do not see each other) and discovery is
limited to this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST). Subprocesses inherit both.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pytest

os.environ["ROS_DOMAIN_ID"] = str(1 + (os.getpid() + int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)) % 100)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")

REPO = Path(__file__).resolve().parents[1]
LINSYS2 = REPO / "config/models/seed000_linsys2.yaml"  # the printed seed-000 model (known-truth data in tests)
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


def call_service(executor: object, client: object, request: object, timeout: float = 10.0) -> object:
    """The response of ``client`` to ``request``, spinning ``executor`` at most ``timeout`` seconds."""
    future = client.call_async(request)
    assert spin_until(executor, future.done, timeout), f"no answer within {timeout:g} s"
    return future.result()


class Proc:
    """A ``python -m`` subprocess whose stdout/stderr lines are collected by threads, so that
    waits on its output are bounded even while it is alive and silent."""

    def __init__(self, *args: str) -> None:
        self.p = subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
        self.out: list[str] = []
        self.err: list[str] = []
        self.readers = [threading.Thread(target=lambda s=stream, k=sink: [k.append(ln.rstrip("\n")) for ln in s],
                                         daemon=True)
                        for stream, sink in ((self.p.stdout, self.out), (self.p.stderr, self.err))]
        for reader in self.readers:
            reader.start()

    def wait_line(self, pattern: str, timeout: float) -> bool:
        """Whether a line of stdout or stderr matches ``pattern`` within ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(re.search(pattern, ln) for ln in self.out + self.err):
                return True
            if self.p.poll() is not None:
                time.sleep(0.1)
                return any(re.search(pattern, ln) for ln in self.out + self.err)
            time.sleep(0.02)
        return False

    def stop(self, timeout: float = 15.0, sig: int = signal.SIGINT) -> int:
        """Send ``sig`` (if running) and return the exit code; killed (-9) if not ended within ``timeout``."""
        if self.p.poll() is None:
            self.p.send_signal(sig)
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:   # never leave a process behind; the caller sees -9
            self.p.kill()
            return self.p.wait(5)

    def text(self) -> str:
        """stdout and stderr lines so far (all of them once the process has ended)."""
        if self.p.poll() is None:
            time.sleep(0.05)
        else:
            for reader in self.readers:
                reader.join(timeout=2.0)
        return "\n".join(self.out + self.err)


def simulate_linsys2(N: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, object]:
    """(u (N, 1), y (N, 1), model): the default model driven by a multisine-plus-square torque
    with its own innovations noise (known-truth data at Ts = 5 ms)."""
    from kf_estimator.model.model_file import load_model

    model = load_model(LINSYS2)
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
    write order, Ts / 2 apart); default: sample by sample, torque first. No offered QoS is
    recorded. Messages are the demo's (kf_estimator.demo.bag_writer). Returns the message count.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    from kf_estimator.demo.bag_writer import TYPESTORE, joint_state, wrench_stamped

    N = len(y)
    order = order or [(i, k) for k in range(N) for i in (0, 1)]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    base, step = int(round(t0 * 1e9)), int(round(Ts * 1e9))
    with Writer(path, version=8, storage_plugin=plugin) as w:
        conns = [w.add_connection(TORQUE, "geometry_msgs/msg/WrenchStamped", typestore=TYPESTORE),
                 w.add_connection(JOINTS, "sensor_msgs/msg/JointState", typestore=TYPESTORE)]
        for n, (i, k) in enumerate(order):
            stamp = base + k * step
            msg = (wrench_stamped(stamp, "arm", (0.0, 0.0, 0.0), (0.0, 0.0, float(u[k, 0]))) if i == 0 else
                   joint_state(stamp, "arm", ["motor"], [0.0], [float(y[k, 0])]))
            w.write(conns[i], base + n * step // 2, TYPESTORE.serialize_cdr(msg, msg.__msgtype__))
    return len(order)


def short_arm_bag(folder: Path, seed: int) -> tuple[Path, np.ndarray, np.ndarray]:
    """(bag, u, y): 1 s of the default model at 5 ms (200 torque + 200 joint messages), sqlite3,
    written to ``folder / "arm"``."""
    u, y, _ = simulate_linsys2(200, seed=seed)
    path = folder / "arm"
    write_arm_bag(path, u, y, 0.005)
    return path, u, y


def stamp_of(t_ns: int) -> object:
    """builtin_interfaces/Time of ``t_ns``."""
    from builtin_interfaces.msg import Time

    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def to_ns(stamp: object) -> int:
    """ns of a builtin_interfaces/Time."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class Harness:
    """An estimator node under test plus a tester node that feeds the arm topics and records outputs.

    ``params``: node parameters (reliable keep-all QoS and a short flush by default). Records per
    output channel name: ``predicted``, ``innovation``, ``std``, ``forecast`` as lists of
    (stamp ns, value), ``nis`` values and ``diagnostics`` (last DiagnosticStatus values dict).
    """

    def __init__(self, ctx: object, executor: object, node_cls: type, node_name: str | None = None,
                 prefix: str = "", **params: object) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import WrenchStamped
        from rclpy.parameter import Parameter
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64

        # the known-truth data of these tests come from linsys2 (simulate_linsys2), so the node runs it
        defaults = {"model_file": str(LINSYS2), "qos": "reliable", "qos_depth": 0, "flush_timeout": 0.2,
                    "diagnostics_period": 0.2}
        if prefix:   # the arm topics under a prefix (e.g. /r1/robot_arm/...)
            defaults.update(inputs=[f"{prefix}{TORQUE}:wrench.torque.z"], outputs=[f"{prefix}{JOINTS}:velocity[0]"])
        defaults.update(params)
        self.params = defaults
        self.ctx, self.executor = ctx, executor
        self.node = node_cls(context=ctx, node_name=node_name,
                             parameter_overrides=[Parameter(k, value=v) for k, v in defaults.items()])
        self.tester = rclpy.create_node(f"tester_{self.node.get_name()}", context=ctx)
        executor.add_node(self.node)
        executor.add_node(self.tester)
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_u = self.tester.create_publisher(WrenchStamped, prefix + TORQUE, qos)
        self.pub_y = self.tester.create_publisher(JointState, prefix + JOINTS, qos)
        self.out: dict[str, list] = {"predicted": [], "innovation": [], "std": [], "forecast": [], "nis": []}
        self.diagnostics: dict[str, str] = {}
        base = f"/{self.node.get_name()}"
        for key, topic in (("predicted", "predicted"), ("innovation", "innovation"), ("std", "innovation_std"),
                           ("forecast", "forecast")):
            self.tester.create_subscription(
                JointState, f"{base}/{topic}/joint_states_velocity_0",
                lambda m, k=key: self._record(k, m), qos)
        self.tester.create_subscription(Float64, f"{base}/nis", lambda m: self.out["nis"].append(m.data), qos)
        self.tester.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        assert spin_until(executor, lambda: self.pub_u.get_subscription_count() > 0
                          and self.pub_y.get_subscription_count() > 0, 10.0), "node did not subscribe"

    def close(self) -> None:
        """Remove both nodes from the executor and destroy them."""
        for n in (self.node, self.tester):
            self.executor.remove_node(n)
            n.destroy_node()

    def _record(self, key: str, msg: object) -> None:
        """Append (stamp ns, velocity[0]) of a one-channel output message (others: foreign garbage, skipped)."""
        if len(msg.velocity) == 1:
            self.out[key].append((to_ns(msg.header.stamp), msg.velocity[0]))

    def _on_diag(self, msg: object) -> None:
        for status in msg.status:
            if status.name.startswith(f"/{self.node.get_name()}"):
                self.diagnostics = {kv.key: kv.value for kv in status.values}

    def torque(self, t_ns: int, value: float) -> None:
        from geometry_msgs.msg import WrenchStamped

        msg = WrenchStamped()
        msg.header.stamp = stamp_of(t_ns)
        msg.wrench.torque.z = float(value)
        self.pub_u.publish(msg)

    def joints(self, t_ns: int, value: float, velocity: list | None = None) -> None:
        from sensor_msgs.msg import JointState

        msg = JointState()
        msg.header.stamp = stamp_of(t_ns)
        msg.name = ["motor"]
        msg.velocity = [float(value)] if velocity is None else velocity
        self.pub_y.publish(msg)

    def send(self, u: np.ndarray, y: np.ndarray, t0: float = 100.0, Ts: float = 0.005,
             order: list[tuple[int, int]] | None = None, spin_every: int = 50) -> None:
        """Publish samples k as torque (0) / joints (1) in ``order`` (default in time order)."""
        base, step = int(round(t0 * 1e9)), int(round(Ts * 1e9))
        order = order or [(i, k) for k in range(len(y)) for i in (0, 1)]
        for n, (i, k) in enumerate(order):
            if i == 0:
                self.torque(base + k * step, u[k, 0])
            else:
                self.joints(base + k * step, y[k, 0])
            if n % spin_every == 0:
                self.executor.spin_once(timeout_sec=0.0)

    def wait_predicted(self, count: int, timeout: float = 20.0) -> None:
        assert spin_until(self.executor, lambda: len(self.out["predicted"]) >= count, timeout), \
            f"{len(self.out['predicted'])} of {count} predictions; {self.node.summary()}"

    def values(self, key: str) -> np.ndarray:
        return np.array([v for _, v in self.out[key]])
