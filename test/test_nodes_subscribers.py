"""The output publishers' cached subscriber counts (real rclpy, own Context per test).

A step publishes only where a subscription is matched, and the node learns that from rclpy's
publisher ``matched`` event (no rcl call per step), from a re-read every RECOUNT_STEPS steps
(a node driven by direct on_message calls, never spun), or, on an rmw without the event, from a
read every step. In each case a subscriber that appears after the publisher must get the outputs
of the steps after it matched; the oracle is the offline core on the same samples.
"""
from __future__ import annotations

import numpy as np
from conftest import JOINTS, TORQUE, Harness, simulate_linsys2, spin_for, spin_until, stamp_of, to_ns

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.estimators.multirate import run
from kf_estimator.model.model_file import load_model
from kf_estimator.nodes import base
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


def bare_node(ros_context: object, **params: object) -> KalmanNode:
    """The Harness's parameters without its tester: nobody subscribes to any output."""
    from conftest import LINSYS2
    from rclpy.parameter import Parameter

    values = {"model_file": str(LINSYS2), "qos": "reliable", "qos_depth": 0, "flush_timeout": 0.2, **params}
    return KalmanNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])


def test_the_matched_event_keeps_the_counts_and_a_later_subscriber_gets_every_later_step(ros_context, executor):
    """Publisher first, subscriber later: the cached count follows the subscription in and out
    (bounded waits), and the late subscriber gets exactly the steps after it matched, equal to
    the core's predictions."""
    u, y, model = simulate_linsys2(200, seed=31)
    h = Harness(ros_context, executor, KalmanNode)
    node = h.node
    pub = node.pub_predicted[0]
    assert node._recount_every == base.RECOUNT_STEPS   # fastrtps has the matched event
    assert spin_until(executor, lambda: node.subscribers[id(pub)] == 1, 10.0)   # the Harness's own tester
    assert node.subscribers[id(node.pub_state)] == 0
    h.send(u[:100], y[:100])
    h.wait_predicted(100)
    spin_for(executor, 0.1)
    got, sub = late_subscriber(h)
    assert spin_until(executor, lambda: node.subscribers[id(pub)] == 2, 10.0)
    h.send(u[100:], y[100:], t0=100.0 + 100 * 0.005)
    h.wait_predicted(200)
    assert spin_until(executor, lambda: len(got) >= 100, 10.0)
    spin_for(executor, 0.1)
    assert [t for t, _ in got] == [T0_NS + k * TS_NS for k in range(100, 200)]
    np.testing.assert_allclose([v for _, v in got], core_predictions(u, y, model)[100:], rtol=0, atol=1e-12)
    assert node.counters.steps == 200 and node.counters.publish_errors == 0
    h.tester.destroy_subscription(sub)
    assert spin_until(executor, lambda: node.subscribers[id(pub)] == 1, 10.0)
    h.close()


def test_without_subscribers_a_step_makes_no_rcl_call(ros_context, monkeypatch):
    """Nobody subscribes: every step (and the re-read only every RECOUNT_STEPS steps) leaves
    get_subscription_count and publish alone; the counters still count every step."""
    from rclpy.publisher import Publisher

    node = bare_node(ros_context)
    calls = {"count": 0, "publish": 0}
    real_count = Publisher.get_subscription_count
    monkeypatch.setattr(Publisher, "get_subscription_count",
                        lambda self: calls.__setitem__("count", calls["count"] + 1) or real_count(self))
    monkeypatch.setattr(Publisher, "publish", lambda self, msg: calls.__setitem__("publish", calls["publish"] + 1))
    u, y, _ = simulate_linsys2(450, seed=5)
    feed(node, u, y)
    node.flush()
    assert node.counters.steps == 450 and node.counters.processed == 900
    assert calls["publish"] == 0
    assert calls["count"] == (450 // base.RECOUNT_STEPS) * len(node._outputs)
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


def test_a_node_fed_directly_finds_a_later_subscriber_within_recount_steps(ros_context, executor):
    """The node is never spun (its matched event never runs): a subscriber in another node,
    appearing after the publishers, gets the outputs from the first re-read on, i.e. of every
    step after at most RECOUNT_STEPS, and they are the core's."""
    import rclpy

    u, y, model = simulate_linsys2(3 * base.RECOUNT_STEPS, seed=9)
    node = bare_node(ros_context, flush_timeout=0.0)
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
    assert node.subscribers[id(pub)] == 0          # not spun: the event has not run
    feed(node, u, y)
    node.flush()
    assert node.subscribers[id(pub)] == 1
    expected = len(y) - base.RECOUNT_STEPS + 1     # steps from the first re-read (step RECOUNT_STEPS) on
    assert spin_until(executor, lambda: len(got) >= expected, 10.0), (len(got), expected)
    spin_for(executor, 0.1)
    first = len(y) - len(got)
    assert first == base.RECOUNT_STEPS - 1
    assert [t for t, _ in got] == [T0_NS + k * TS_NS for k in range(first, len(y))]
    np.testing.assert_allclose([v for _, v in got], core_predictions(u, y, model)[first:], rtol=0, atol=1e-12)
    executor.remove_node(tester)
    tester.destroy_node()
    node.destroy_node()


def test_an_rmw_without_the_matched_event_reads_the_counts_every_step(ros_context, executor, monkeypatch):
    """When creating a publisher with the matched event raises UnsupportedEventTypeError, the
    node creates it without and reads the counts every step: a later subscriber gets every
    step after it matched, as with the event."""
    real_create = KalmanNode.create_publisher

    def no_matched_event(self, *args, event_callbacks=None, **kwargs):
        if event_callbacks is not None and event_callbacks.matched is not None:
            raise base.UnsupportedEventTypeError("matched event not supported")
        return real_create(self, *args, **kwargs)

    monkeypatch.setattr(KalmanNode, "create_publisher", no_matched_event)
    u, y, model = simulate_linsys2(120, seed=12)
    h = Harness(ros_context, executor, KalmanNode)
    node = h.node
    assert node._recount_every == 1 and all(not p.event_handlers or all(
        "MATCHED" not in str(e.event_type) for e in p.event_handlers) for p in node._outputs)
    h.send(u[:60], y[:60])
    h.wait_predicted(60)
    spin_for(executor, 0.1)
    got, _ = late_subscriber(h, "innovation_std")
    assert spin_until(executor, lambda: node.pub_std[0].get_subscription_count() == 2, 10.0)
    h.send(u[60:], y[60:], t0=100.0 + 60 * 0.005)
    h.wait_predicted(120)
    assert spin_until(executor, lambda: len(got) >= 60, 10.0)
    spin_for(executor, 0.1)
    tr = run(build_estimator("kalman", load_model(h.params["model_file"])), u, y)
    assert [t for t, _ in got] == [T0_NS + k * TS_NS for k in range(60, 120)]
    np.testing.assert_allclose([v for _, v in got], np.sqrt(tr.S[60:, 0, 0]), rtol=0, atol=1e-12)
    h.close()
