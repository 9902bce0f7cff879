"""Time faults and QoS faults against a running node, in-process on real rclpy (issue 8).

A bag looped by ``bag_player --loop`` (a backward stamp jump every loop) resets the filter and
every loop's predictions equal the core's on the bag; /clock paused then resumed (timer mode,
sim time) neither resets nor loses the timeline, a restarted /clock resets; a measurement
topic silent for longer than sensor_timeout gives predict-only steps reported on /diagnostics
and the filter resumes on its return; a publisher destroyed and recreated mid-stream loses
nothing; a publisher with incompatible QoS is reported. Every wait is bounded.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
from conftest import JOINTS, LINSYS2, TORQUE, Harness, simulate_linsys2, spin_for, spin_until

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.estimators.multirate import run
from kf_estimator.model.model_file import load_model
from kf_estimator.nodes.kalman_node import KalmanNode

MODEL = LINSYS2  # the model the Harness runs (the known-truth data come from it)
TS_NS = 5_000_000


def core(u: np.ndarray, y: np.ndarray) -> np.ndarray:
    return run(build_estimator("kalman", load_model(MODEL)), u, y).y_pred[:, 0]


def segments(stamped: list[tuple[int, float]]) -> list[list[tuple[int, float]]]:
    """Split (stamp, value) pairs where the stamp goes backwards."""
    out: list[list[tuple[int, float]]] = [[]]
    for t, v in stamped:
        if out[-1] and t < out[-1][-1][0]:
            out.append([])
        out[-1].append((t, v))
    return out


class StatusLog:
    """Every DiagnosticStatus of one node on /diagnostics: (level, message, values)."""

    def __init__(self, h: Harness) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        self.items: list[tuple[int, str, dict[str, str]]] = []
        name = f"/{h.node.get_name()}"
        h.tester.create_subscription(DiagnosticArray, "/diagnostics", lambda m: self.items.extend(
            (int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level), s.message,
             {kv.key: kv.value for kv in s.values}) for s in m.status if s.name.startswith(name)), 50)


def write_joint_bag(path, u: np.ndarray, y: np.ndarray, Ts: float, t0: float = 100.0) -> None:
    """One-topic robot-arm bag: JointState effort[0] = torque u, velocity[0] = speed y at t0 + k Ts."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.LATEST)
    T = ts.types
    base, step = int(round(t0 * 1e9)), int(round(Ts * 1e9))
    with Writer(path, version=8) as w:
        conn = w.add_connection(JOINTS, T["sensor_msgs/msg/JointState"].__msgtype__, typestore=ts)
        for k in range(len(y)):
            t = base + k * step
            header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
                sec=t // 1_000_000_000, nanosec=t % 1_000_000_000), frame_id="arm")
            msg = T["sensor_msgs/msg/JointState"](header=header, name=["motor"], position=np.zeros(0),
                                                  velocity=np.array([y[k, 0]]), effort=np.array([u[k, 0]]))
            w.write(conn, t, ts.serialize_cdr(msg, msg.__msgtype__))


def test_bag_looped_by_bag_player_resets_and_every_loop_is_predicted_right(ros_context, executor, tmp_path):
    """``bag_player --loop --rate 0`` on a one-topic bag (torque in JointState.effort, speed in .velocity):
    one reset per loop, and every complete loop's predictions equal the core's on the bag (exact)."""
    N = 300                                        # 1.5 s: each loop jumps back 1.5 s > time_jump_threshold 1 s
    u, y, _ = simulate_linsys2(N, seed=31)
    bag = tmp_path / "loop"
    write_joint_bag(bag, u, y, 0.005)
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    params = {"model_file": str(LINSYS2), "qos": "reliable", "qos_depth": 0, "flush_timeout": 0.2,
              "inputs": [f"{JOINTS}:effort[0]"],
              "outputs": [f"{JOINTS}:velocity[0]"]}
    node = KalmanNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    tester = rclpy.create_node("loop_tester", context=ros_context)
    predicted: list[tuple[int, float]] = []
    tester.create_subscription(JointState, "/kalman_node/predicted/joint_states_velocity_0", lambda m: predicted.append(
        (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, m.velocity[0])),
        QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
    executor.add_node(node)
    executor.add_node(tester)
    player = subprocess.Popen([sys.executable, "-m", "kf_estimator.tools.bag_player", str(bag), "--loop",
                               "--rate", "0", "-w", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert spin_until(executor, lambda: node.counters.received >= 2 * N + 20, 90.0), node.summary()
    finally:
        player.send_signal(signal.SIGINT)
        try:
            player.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            player.kill()
            player.communicate(timeout=5)
    last, deadline = -1, time.monotonic() + 20.0
    while node.counters.received != last and time.monotonic() < deadline:   # until delivery has stopped
        last = node.counters.received
        spin_for(executor, 1.0)
    node.flush()
    c = node.counters
    assert c.received == c.processed and len(node.buffer) == 0
    spin_for(executor, 0.5)
    loops = segments(predicted)
    assert len(loops) >= 3, [len(s) for s in loops]
    assert c.time_jumps == c.resets == len(loops) - 1 and c.late == 0 and c.rejected_total == 0
    assert c.received == c.processed + len(node.buffer)
    want = core(u, y)
    for seg in loops[:-1]:                         # complete loops, each from a fresh filter
        assert [t for t, _ in seg] == [100_000_000_000 + k * TS_NS for k in range(N)]
        np.testing.assert_allclose([v for _, v in seg], want, rtol=0, atol=1e-12)
    tail = loops[-1]                               # the interrupted loop: a prefix of the same numbers
    np.testing.assert_allclose([v for _, v in tail], want[:len(tail)], rtol=0, atol=1e-12)
    for n in (node, tester):
        executor.remove_node(n)
        n.destroy_node()


def test_loop_boundary_straddled_by_two_topics_resets_once(ros_context, executor):
    """Loop 2 starts on the torque topic before loop 1's last joint state arrives: one reset
    (confirmed by the torque topic's second message of loop 2), the joint state still belongs
    to loop 1's timeline (its own topic has not jumped yet) and is used there; both loops are
    the core's predictions."""
    N = 300
    u, y, _ = simulate_linsys2(N, seed=34)
    h = Harness(ros_context, executor, KalmanNode)
    order = [(i, k) for k in range(N) for i in (0, 1)]
    h.send(u, y, order=order[:-1])                 # loop 1 without its last joint state
    assert spin_until(executor, lambda: h.node.counters.received == 2 * N - 1, 20.0)
    h.torque(100_000_000_000, u[0, 0])             # loop 2 starts on the torque topic ...
    assert spin_until(executor, lambda: h.node.counters.received == 2 * N, 10.0)
    h.joints(100_000_000_000 + (N - 1) * TS_NS, y[N - 1, 0])   # ... before loop 1's last joint state arrives
    assert spin_until(executor, lambda: h.node.counters.received == 2 * N + 1, 10.0)
    h.send(u, y, order=order[1:])                  # the rest of loop 2
    assert spin_until(executor, lambda: h.node.counters.received == 4 * N, 20.0)
    h.node.flush()
    spin_for(executor, 0.2)
    c = h.node.counters
    try:
        assert c.time_jumps == 1 and c.resets == 1 and c.late == 0 and c.processed == 4 * N, h.node.summary()
        assert spin_until(executor, lambda: len(h.out["predicted"]) == 2 * N, 10.0), len(h.out["predicted"])
        loops = segments(h.out["predicted"])
        assert len(loops) == 2
        for loop in loops:
            np.testing.assert_allclose([v for _, v in loop], core(u, y), rtol=0, atol=1e-12)
    finally:
        h.close()


def _clock(pub, t_ns: int) -> None:
    from rosgraph_msgs.msg import Clock

    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = divmod(int(t_ns), 1_000_000_000)
    pub.publish(msg)


def _tick(h: Harness, pub, t_ns: int, ticks: int, start: int) -> int:
    """``ticks`` /clock steps of 5 ms from ``t_ns`` with torque and joint messages; returns the new time."""
    for i in range(ticks):
        t_ns += TS_NS
        _clock(pub, t_ns)
        h.torque(t_ns, 0.01)
        h.joints(t_ns, 0.1 * np.sin(0.01 * (start + i)))
        h.executor.spin_once(timeout_sec=0.002)
        h.executor.spin_once(timeout_sec=0.0)
    spin_for(h.executor, 0.05)
    return t_ns


def test_clock_paused_resumed_and_restarted(ros_context, executor):
    """Timer mode on sim time: no steps while /clock is paused, no reset on resume, a reset when it restarts."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    h = Harness(ros_context, executor, KalmanNode, mode="timer", prediction_period=0.005, use_sim_time=True)
    clock = h.tester.create_publisher(Clock, "/clock", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    assert spin_until(executor, lambda: clock.get_subscription_count() > 0, 10.0)
    t = _tick(h, clock, 1_000 * 1_000_000_000, 60, 0)
    assert spin_until(executor, lambda: len(h.out["predicted"]) == h.node.counters.steps, 5.0)  # in flight
    n_run = h.node.counters.steps
    assert n_run >= 20, n_run
    spin_for(executor, 0.6)                        # /clock paused for 0.6 s of wall time
    assert h.node.counters.steps <= n_run + 1
    t = _tick(h, clock, t, 60, 60)                 # resumed where it stopped
    assert spin_until(executor, lambda: len(h.out["predicted"]) >= n_run + 20, 5.0), h.node.summary()
    n_resumed = len(h.out["predicted"])
    stamps = [s for s, _ in h.out["predicted"]]
    assert all(b > a for a, b in zip(stamps, stamps[1:])) and stamps[-1] <= t
    assert h.node.counters.time_jumps == 0 and h.node.counters.resets == 0
    _tick(h, clock, 10 * 1_000_000_000, 60, 120)   # the clock restarts 990 s earlier
    assert spin_until(executor, lambda: h.node.counters.time_jumps == 1, 5.0), h.node.summary()
    assert h.node.counters.resets == 1
    assert len(h.out["predicted"]) >= n_resumed + 20, "no predictions after the clock restarted"
    h.close()


def test_silent_sensor_predicts_only_is_reported_and_recovers(ros_context, executor):
    u, y, _ = simulate_linsys2(240, seed=32)
    h = Harness(ros_context, executor, KalmanNode, sensor_timeout=0.2)
    log = StatusLog(h)
    gap = range(100, 180)                          # 0.4 s without joint states (> sensor_timeout)
    order = [(i, k) for k in range(240) for i in (0, 1) if not (i == 1 and k in gap)]
    first = [(i, k) for i, k in order if k < 170]
    h.send(u, y, order=first)
    assert spin_until(executor, lambda: h.node.counters.received == len(first) and h.node.counters.steps >= 160, 20.0)
    h.node.publish_diagnostics()
    assert spin_until(executor, lambda: any(v.get("sensor_timeout") == JOINTS for _, _, v in log.items), 5.0)
    level, message, _ = next(x for x in log.items if x[2].get("sensor_timeout") == JOINTS)
    assert level == 1 and "sensor timeout" in message and JOINTS in message and "predicting only" in message
    h.send(u, y, order=[(i, k) for i, k in order if k >= 170])
    h.wait_predicted(240)
    spin_for(executor, 0.1)
    h.node.publish_diagnostics()
    assert spin_until(executor, lambda: log.items[-1][2].get("sensor_timeout") == "none", 5.0)
    y_gap = y.copy()
    y_gap[list(gap), 0] = np.nan
    np.testing.assert_allclose(h.values("predicted"), core(u, y_gap), rtol=0, atol=1e-12)
    assert len(h.out["innovation"]) == 240 - len(gap)
    assert h.node.counters.resets == 0
    h.close()


def test_publisher_destroyed_and_recreated_mid_stream_loses_nothing(ros_context, executor):
    from geometry_msgs.msg import WrenchStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    u, y, _ = simulate_linsys2(200, seed=33)
    h = Harness(ros_context, executor, KalmanNode)
    h.send(u[:100], y[:100])
    assert spin_until(executor, lambda: h.node.counters.received == 200, 20.0)
    h.tester.destroy_publisher(h.pub_u)
    h.tester.destroy_publisher(h.pub_y)
    spin_for(executor, 0.3)
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    h.pub_u = h.tester.create_publisher(WrenchStamped, TORQUE, qos)
    h.pub_y = h.tester.create_publisher(JointState, JOINTS, qos)
    assert spin_until(executor, lambda: h.pub_u.get_subscription_count() > 0 and h.pub_y.get_subscription_count() > 0,
                      10.0)
    h.send(u[100:], y[100:], t0=100.0 + 100 * 0.005)
    h.wait_predicted(200)
    spin_for(executor, 0.1)
    c = h.node.counters
    assert c.received == c.processed == 400 and c.late == 0 and c.rejected_total == 0 and c.resets == 0
    np.testing.assert_allclose(h.values("predicted"), core(u, y), rtol=0, atol=1e-12)
    h.close()


def _best_effort_publisher(h: Harness):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    pub = h.tester.create_publisher(JointState, JOINTS, QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        h.executor.spin_once(timeout_sec=0.05)
    return pub


def test_incompatible_qos_publisher_is_logged(ros_context, executor, capfd):
    """A best-effort publisher cannot feed the node's reliable subscription: rclpy's incompatible-QoS
    event is raised and logged (not silent)."""
    h = Harness(ros_context, executor, KalmanNode, qos="reliable")
    capfd.readouterr()
    _best_effort_publisher(h)
    err = capfd.readouterr().err
    assert "incompatible QoS" in err and JOINTS in err and "RELIABILITY" in err, err
    h.close()


def test_incompatible_qos_publisher_is_reported_on_diagnostics(ros_context, executor):
    h = Harness(ros_context, executor, KalmanNode, qos="reliable")
    log = StatusLog(h)
    _best_effort_publisher(h)
    h.node.publish_diagnostics()
    try:
        assert spin_until(executor, lambda: bool(log.items), 5.0)
        level, message, values = log.items[-1]
        assert int(values.get("incompatible_qos", "0")) >= 1 and level >= 1 and "QoS" in message
    finally:
        h.close()


def test_a_sensor_paused_longer_than_the_jump_threshold_resumes_without_a_reset(ros_context, executor):
    """Joint states missing for 2 s of stamps (> time_jump_threshold 1 s) while the torque goes on:
    the topic's own stamps move 2 s forward, in line with the torque's, so it is no time jump; the
    filter predicts through the gap and the predictions are the core's with the gap as NaN."""
    N = 600
    u, y, _ = simulate_linsys2(N, seed=35)
    gap = range(100, 500)
    h = Harness(ros_context, executor, KalmanNode, sensor_timeout=0.2, flush_timeout=0.0)
    try:
        h.send(u, y, order=[(i, k) for k in range(N) for i in (0, 1) if not (i == 1 and k in gap)])
        assert spin_until(executor, lambda: h.node.counters.received == 2 * N - len(gap), 20.0)
        h.node.flush()
        h.wait_predicted(N)
        c = h.node.counters
        assert c.time_jumps == 0 and c.resets == 0 and c.late == 0 and c.rejected_total == 0, h.node.summary()
        y_gap = y.copy()
        y_gap[list(gap), 0] = np.nan
        np.testing.assert_allclose(h.values("predicted"), core(u, y_gap), rtol=0, atol=1e-12)
    finally:
        h.close()
