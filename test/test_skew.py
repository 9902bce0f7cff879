"""Topic skew (issue 20, item 2): one input topic stamped ahead of another is no time jump.

A skew below time_jump_threshold changes nothing; above it the messages are still used as
stamped (no late message, no reset, no duplicate step) and the node says what it sees
(``topic_skew`` counted, WARN on /diagnostics). A backlog delivered one topic after the other
(as the EventsExecutor takes it) is no jump and no skew either.
"""
from __future__ import annotations

import numpy as np
import pytest
from conftest import JOINTS, TORQUE, Harness, simulate_linsys2, spin_for, spin_until

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.estimators.multirate import run
from kf_estimator.model.model_file import load_model
from kf_estimator.nodes.armax_rls_node import ArmaxRlsNode
from kf_estimator.nodes.kalman_node import KalmanNode
from kf_estimator.nodes.pf_node import PFNode
from kf_estimator.nodes.timelines import Timelines

MS = 1_000_000
S = 1000 * MS
T0 = 100 * S
P = 5 * MS


def test_skew_is_counted_once_when_both_topics_move_and_not_for_a_backlog():
    tl = Timelines(["/u", "/y"], jump=S)
    for k in range(1000):                      # /u 1.5 s ahead all along, in real time
        tl.offer("/u", T0 + 1500 * MS + k * P, k)
        tl.offer("/y", T0 + k * P, k)
        tl.check_skew(k * 0.005)
    assert tl.skews == 1 and tl.skew == ("/u", "/y", 1500 * MS)
    fast = Timelines(["/u", "/y"], jump=S)
    for k in range(1000):                      # the same stamps delivered within 1 s of steady time
        fast.offer("/u", T0 + 1500 * MS + k * P, k)
        fast.offer("/y", T0 + k * P, k)
        fast.check_skew(k * 0.001)
    assert fast.skews == 0
    backlog = Timelines(["/u", "/y"], jump=S)
    for topic in ("/u", "/y"):                 # all of /u, then all of /y: 5 s of stamps each
        for k in range(1000):
            backlog.offer(topic, T0 + k * P, k)
            backlog.check_skew(k * 0.005)
    assert backlog.skews == 0 and backlog.skew is None
    chunks = Timelines(["/u", "/y"], jump=S)
    for c in range(10):                        # chunks of 400 messages (2 s of stamps), 0.2 s each
        for topic in ("/u", "/y"):
            for k in range(400 * c, 400 * (c + 1)):
                chunks.offer(topic, T0 + k * P, k)
                chunks.check_skew(0.4 * c + (0.2 if topic == "/y" else 0.0) + (k % 400) * 0.0005)
    assert chunks.skews == 0
    assert backlog.check_skew(100.0, silent=["/y"]) is False


def publish_skewed(h: Harness, u: np.ndarray, y: np.ndarray, lead: int) -> None:
    """Torque sample k stamped ``lead`` steps after joint-state sample k, both published at their
    joint-state time in real time (a publisher whose clock runs ahead)."""
    import time

    start = time.monotonic()
    for k in range(len(y)):
        h.torque(T0 + lead * P + k * P, u[k, 0])
        h.joints(T0 + k * P, y[k, 0])
        while time.monotonic() - start < (k + 1) * P * 1e-9:
            h.executor.spin_once(timeout_sec=0.001)


def core_on_grid(u: np.ndarray, y: np.ndarray, lead: int, model_file) -> np.ndarray:
    """The core's predictions when the torque sample k is stamped ``lead`` steps after output sample k."""
    N = len(y)
    ug = np.zeros((N + lead, 1))
    ug[lead:] = u
    yg = np.full((N + lead, 1), np.nan)
    yg[:N] = y
    return run(build_estimator("kalman", load_model(model_file)), ug, yg).y_pred[:, 0]


@pytest.mark.parametrize("lead_ms", [900, 1500])
def test_torque_stamped_ahead_of_the_joint_states(ros_context, executor, lead_ms):
    N = 600
    lead = lead_ms * MS // P
    u, y, _ = simulate_linsys2(N, seed=61)
    h = Harness(ros_context, executor, KalmanNode)
    try:
        publish_skewed(h, u, y, lead)
        h.wait_predicted(N + lead)
        spin_for(executor, 0.2)
        c = h.node.counters
        assert c.late == 0 and c.time_jumps == 0 and c.resets == 0 and c.rejected_total == 0, h.node.summary()
        assert c.processed == 2 * N and c.topic_skew == (1 if lead_ms > 1000 else 0)
        stamps = [t for t, _ in h.out["predicted"]]
        assert stamps == [T0 + k * P for k in range(N + lead)]           # no duplicate, none missing
        np.testing.assert_allclose(h.values("predicted"), core_on_grid(u, y, lead, h.params["model_file"]),
                                   rtol=0, atol=1e-12)
    finally:
        h.close()


@pytest.mark.parametrize("node_cls,params", [
    (PFNode, {"particles": 100, "seed": 3}),
    (ArmaxRlsNode, {"model_file": "", "orders": [2.0, 2.0, 2.0, 1.0], "prediction_period": 0.005}),
])
def test_skew_above_the_threshold_is_reported_by_every_node(ros_context, executor, node_cls, params):
    """1.5 s of skew, reported on /diagnostics (WARN naming both topics) while it lasts."""
    from diagnostic_msgs.msg import DiagnosticArray

    N = 600
    u, y, _ = simulate_linsys2(N, seed=62)
    h = Harness(ros_context, executor, node_cls, **params)
    statuses = []
    h.tester.create_subscription(DiagnosticArray, "/diagnostics", lambda m: statuses.extend(
        s for s in m.status if s.name.startswith(f"/{h.node.get_name()}")), 50)
    try:
        publish_skewed(h, u, y, 1500 * MS // P)
        assert spin_until(executor, lambda: h.node.counters.received == 2 * N, 20.0)
        h.node.publish_diagnostics()
        assert spin_until(executor, lambda: any("topic skew" in s.message for s in statuses), 5.0), \
            [s.message for s in statuses]
        status = next(s for s in statuses if "topic skew" in s.message)
        level = int.from_bytes(status.level, "little") if isinstance(status.level, bytes) else int(status.level)
        assert level == 1 and TORQUE in status.message and JOINTS in status.message
        assert {kv.key: kv.value for kv in status.values}["topic_skew"] == "1"
        h.node.flush()
        c = h.node.counters
        assert c.late == 0 and c.time_jumps == 0 and c.resets == 0 and c.processed == 2 * N, h.node.summary()
        assert spin_until(executor, lambda: len(h.out["predicted"]) == c.steps, 10.0)
        stamps = [t for t, _ in h.out["predicted"]]
        assert len(set(stamps)) == len(stamps) == N + 300
    finally:
        h.close()


def test_a_burst_delivered_one_topic_after_the_other_is_no_jump(ros_context):
    """All 1,000 torque messages (5 s of stamps), then all 1,000 joint states, reliable keep-all,
    spun by the EventsExecutor (which takes a backlog one subscription at a time): the steps are
    those of in-order delivery (the core's predictions), no jump, no skew."""
    from kf_estimator.nodes.executor import events_executor_class

    factory = events_executor_class()
    if factory is None:
        pytest.skip("this rclpy has no EventsExecutor")
    executor = factory(context=ros_context)
    N = 1000
    u, y, _ = simulate_linsys2(N, seed=63)
    h = Harness(ros_context, executor, KalmanNode)
    try:
        order = [(0, k) for k in range(N)] + [(1, k) for k in range(N)]
        h.send(u, y, order=order, spin_every=10_000)
        h.wait_predicted(N, timeout=60.0)
        spin_for(executor, 0.2)
        c = h.node.counters
        assert c.time_jumps == 0 and c.resets == 0 and c.late == 0 and c.topic_skew == 0, h.node.summary()
        assert [t for t, _ in h.out["predicted"]] == [T0 + k * P for k in range(N)]
        want = run(build_estimator("kalman", load_model(h.params["model_file"])), u, y).y_pred[:, 0]
        np.testing.assert_allclose(h.values("predicted"), want, rtol=0, atol=1e-12)
    finally:
        h.close()
        executor.shutdown(timeout_sec=1.0)
