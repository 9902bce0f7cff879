"""The output publishers' subscriber counts, read each step on the rcl publisher (real rclpy,
own Context per test).

A step publishes only where a subscription is matched. A subscriber that appears after the
publisher must get the outputs of every step after it matched, whether the node is spun (by
either executor) or fed by direct on_message calls; the oracle is the offline core on the same
samples.
"""
from __future__ import annotations

import numpy as np
from conftest import JOINTS, TORQUE, Harness, simulate_linsys2, spin_for, spin_until, stamp_of, to_ns

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.estimators.multirate import run
from kf_estimator.nodes.kalman_node import KalmanNode

T0_NS = 100_000_000_000
TS_NS = 5_000_000


def core_predictions(u: np.ndarray, y: np.ndarray, model: object) -> np.ndarray:
    """y(k|k-1) of the offline KF on the samples (the node's ~/predicted)."""
    return run(build_estimator("kalman", model), u, y).y_pred[:, 0]


def late_subscriber(h: Harness, name: str = "predicted") -> tuple[list[tuple[int, float]], object]:
    """(its (stamp ns, value) list, the subscription): a second tester subscription on the
    node's ~/<name>/joint_states_velocity_0, created now."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    got: list[tuple[int, float]] = []
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    sub = h.tester.create_subscription(JointState, f"/{h.node.get_name()}/{name}/joint_states_velocity_0",
                                       lambda m: got.append((to_ns(m.header.stamp), m.velocity[0])), qos)
    return got, sub


def bare_node(ros_context: object, name: str, **params: object) -> KalmanNode:
    """The Harness's parameters without its tester (a node name of its own: topics no other test
    uses): nobody subscribes to any output."""
    from conftest import LINSYS2
    from rclpy.parameter import Parameter

    values = {"model_file": str(LINSYS2), "qos": "reliable", "qos_depth": 0, "flush_timeout": 0.2, **params}
    return KalmanNode(context=ros_context, node_name=name,
                      parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])


def test_a_later_subscriber_gets_every_step_after_it_matched(ros_context, executor):
    """Publisher first, subscriber later (bounded waits): the step's counts follow the
    subscription in and out, and the late subscriber gets exactly the steps after it matched,
    equal to the core's predictions."""
    u, y, model = simulate_linsys2(200, seed=31)
    h = Harness(ros_context, executor, KalmanNode, node_name="kalman_late_subscriber")
    node = h.node
    pub = node.pub_predicted[0]
    h.send(u[:100], y[:100])
    h.wait_predicted(100)
    spin_for(executor, 0.1)
    assert node.subscribers[id(pub)] == 1 and node.subscribers[id(node.pub_state)] == 0   # the Harness's tester
    got, sub = late_subscriber(h)
    assert spin_until(executor, lambda: pub.get_subscription_count() == 2, 10.0)
    h.send(u[100:], y[100:], t0=100.0 + 100 * 0.005)
    h.wait_predicted(200)
    assert spin_until(executor, lambda: len(got) >= 100, 10.0)
    spin_for(executor, 0.1)
    assert [t for t, _ in got] == [T0_NS + k * TS_NS for k in range(100, 200)]
    np.testing.assert_allclose([v for _, v in got], core_predictions(u, y, model)[100:], rtol=0, atol=1e-12)
    assert node.counters.steps == 200 and node.counters.publish_errors == 0
    assert node.subscribers[id(pub)] == 2
    h.tester.destroy_subscription(sub)
    assert spin_until(executor, lambda: pub.get_subscription_count() == 1, 10.0)
    node.count_subscribers()
    assert node.subscribers[id(pub)] == 1
    h.close()


def test_without_subscribers_nothing_is_built_or_published(ros_context, monkeypatch):
    """Nobody subscribes: no step publishes or fills a message; the counters still count every step."""
    from rclpy.publisher import Publisher

    from kf_estimator.nodes.messages import ChannelMessage

    node = bare_node(ros_context, "kalman_unsubscribed")
    calls = {"fill": 0, "publish": 0}
    real_fill = ChannelMessage.fill
    monkeypatch.setattr(ChannelMessage, "fill",
                        lambda self, *a: calls.__setitem__("fill", calls["fill"] + 1) or real_fill(self, *a))
    monkeypatch.setattr(Publisher, "publish", lambda self, msg: calls.__setitem__("publish", calls["publish"] + 1))
    u, y, _ = simulate_linsys2(450, seed=5)
    feed(node, u, y)
    node.flush()
    assert node.counters.steps == 450 and node.counters.processed == 900
    assert calls == {"fill": 0, "publish": 0}
    assert set(node.subscribers.values()) == {0} and len(node.subscribers) == len(node.outputs.step_publishers) == 5
    node.destroy_node()


def feed(node: KalmanNode, u: np.ndarray, y: np.ndarray, first: int = 0) -> None:
    """Call on_message directly (no executor) with samples k = first.. of torque then joints."""
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState

    torque, joints = node.groups[TORQUE], node.groups[JOINTS]
    for k in range(len(y)):
        t = stamp_of(T0_NS + (first + k) * TS_NS)
        w = WrenchStamped()
        w.header.stamp = t
        w.wrench.torque.z = float(u[k, 0])
        node.on_message(torque, w)
        js = JointState()
        js.header.stamp = t
        js.name, js.velocity = ["motor"], [float(y[k, 0])]
        node.on_message(joints, js)


def test_a_node_fed_directly_publishes_to_a_later_subscriber(ros_context, executor):
    """The node is never spun (on_message called directly, as a replay tool does): a subscriber
    in another node, appearing after the publishers, gets the outputs of every step, and they
    are the core's."""
    import rclpy

    u, y, model = simulate_linsys2(300, seed=9)
    node = bare_node(ros_context, "kalman_fed_directly", flush_timeout=0.0)
    tester = rclpy.create_node("tester_direct", context=ros_context)
    executor.add_node(tester)   # only the tester is spun
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    got: list[tuple[int, float]] = []
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    tester.create_subscription(JointState, f"/{node.get_name()}/predicted/joint_states_velocity_0",
                               lambda m: got.append((to_ns(m.header.stamp), m.velocity[0])), qos)
    pub = node.pub_predicted[0]
    assert spin_until(executor, lambda: pub.get_subscription_count() == 1, 10.0)
    assert node.subscribers[id(pub)] == 0          # no step yet
    feed(node, u, y)
    node.flush()
    assert node.subscribers[id(pub)] == 1
    assert spin_until(executor, lambda: len(got) >= len(y), 10.0), len(got)
    spin_for(executor, 0.1)
    assert [t for t, _ in got] == [T0_NS + k * TS_NS for k in range(len(y))]
    np.testing.assert_allclose([v for _, v in got], core_predictions(u, y, model), rtol=0, atol=1e-12)
    executor.remove_node(tester)
    tester.destroy_node()
    node.destroy_node()


def test_the_events_executor_publishes_from_the_first_step(ros_context):
    """Subscriptions matched before the data (the Harness's): with the EventsExecutor, which
    runs a backlog of messages before other events, every step is still published."""
    from kf_estimator.nodes.executor import events_executor_class, make_executor

    if events_executor_class() is None:
        import pytest
        pytest.skip("this rclpy has no rclpy.experimental.EventsExecutor")
    ex, _ = make_executor(ros_context, "events")
    try:
        u, y, model = simulate_linsys2(300, seed=4)
        h = Harness(ros_context, ex, KalmanNode, node_name="kalman_events_first_step")
        h.send(u, y, spin_every=1000)
        h.wait_predicted(300)
        spin_for(ex, 0.1)
        assert [t for t, _ in h.out["predicted"]] == [T0_NS + k * TS_NS for k in range(300)]
        np.testing.assert_allclose(h.values("predicted"), core_predictions(u, y, model), rtol=0, atol=1e-12)
        h.close()
    finally:
        ex.shutdown(timeout_sec=1.0)
