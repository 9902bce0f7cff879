"""The outputs part of the nodes on a plain rclpy node (own Context): which step messages are
published, with which stamps and frames, to subscribers and to a tap; refused messages counted."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import spin_until

from kf_estimator.data.channels import parse_channel
from kf_estimator.estimators.base import StepResult
from kf_estimator.nodes.diagnostics import Counters
from kf_estimator.nodes.intake import topic_groups
from kf_estimator.nodes.transport import output_qos

JOINTS = "/out_test/joints"
PERIOD = 5_000_000


def result(corrected: bool) -> StepResult:
    y = np.array([1.5, -0.5])
    e = np.array([0.25, np.nan]) if corrected else np.full(2, np.nan)
    return StepResult(y_pred=y, innovation=e, S=np.diag([4.0, 9.0]), nis=0.7, n_measured=1, y_corr=y,
                      x=np.array([1.0, 2.0, 3.0]), P=np.eye(3), corrected=corrected)


@pytest.fixture
def outputs(ros_context):
    from rclpy.node import Node

    from kf_estimator.nodes.outputs import StepOutputs

    node = Node("outputs_under_test", context=ros_context)
    channels = [parse_channel(f"{JOINTS}:velocity[0]"), parse_channel(f"{JOINTS}:position[1]")]
    groups = topic_groups([], channels, [])
    counters = Counters()
    out = StepOutputs(node, channels, [groups[JOINTS]] * 2, 3, 4, PERIOD, "", output_qos(0), counters)
    groups[JOINTS].frame_id = "learned"
    try:
        yield node, out, counters
    finally:
        node.destroy_node()


def test_every_step_message_reaches_a_tap_with_its_stamp_and_frame(outputs):
    node, out, _ = outputs
    got = []
    out.tap(lambda pub, msg, t: got.append((pub.topic_name, t, _value(msg))))
    t = 1_000_000_000
    out.publish_step(t, result(corrected=True), np.array([7.0, 8.0]))
    topics = [g[0] for g in got]
    base = "/outputs_under_test"
    assert topics == [f"{base}/predicted/joints_velocity_0", f"{base}/innovation_std/joints_velocity_0",
                      f"{base}/innovation/joints_velocity_0", f"{base}/forecast/joints_velocity_0",
                      f"{base}/predicted/joints_position_1", f"{base}/innovation_std/joints_position_1",
                      f"{base}/forecast/joints_position_1", f"{base}/state", f"{base}/nis"]
    values = {topic: (t_step, v) for topic, t_step, v in got}
    assert values[f"{base}/predicted/joints_velocity_0"][1] == (1.5, t, "learned")
    assert values[f"{base}/innovation_std/joints_position_1"][1] == (3.0, t, "learned")
    assert values[f"{base}/forecast/joints_position_1"][1] == (8.0, t + 4 * PERIOD, "learned")
    assert values[f"{base}/state"][1] == [1.0, 2.0, 3.0] and values[f"{base}/nis"][1] == 0.7
    assert all(t_step == t for t_step, _ in values.values())
    got.clear()
    out.publish_step(t, result(corrected=False), None)
    assert not any("innovation/" in g[0] or "forecast" in g[0] or g[0].endswith("/nis") for g in got)


def test_without_subscribers_or_tap_nothing_is_published(outputs, monkeypatch):
    from rclpy.publisher import Publisher

    node, out, _ = outputs
    calls = []
    monkeypatch.setattr(Publisher, "publish", lambda self, msg: calls.append(self.topic_name))
    out.publish_step(1, result(corrected=True), np.zeros(2))
    assert calls == [] and set(out.subscribers.values()) == {0} and len(out.step_publishers) == 2 * 4 + 2


def test_a_subscriber_is_counted_and_gets_only_its_topic(outputs, ros_context, executor, monkeypatch):
    from rclpy.publisher import Publisher
    from sensor_msgs.msg import JointState

    node, out, _ = outputs
    executor.add_node(node)
    got = []
    sub = node.create_subscription(JointState, "/outputs_under_test/predicted/joints_position_1",
                                   lambda m: got.append((m.position[1], m.header.frame_id)), output_qos(0))
    assert spin_until(executor, lambda: out.count_subscribers() or out.subscribers[id(out.predicted[1])] == 1, 5.0)
    published = []
    real = Publisher.publish
    monkeypatch.setattr(Publisher, "publish", lambda self, msg: published.append(self.topic_name) or real(self, msg))
    out.publish_step(1_000, result(corrected=False), None)
    assert published == ["/outputs_under_test/predicted/joints_position_1"]
    assert spin_until(executor, lambda: got == [(-0.5, "learned")], 5.0), got
    node.destroy_subscription(sub)


def test_a_refused_message_is_counted_and_the_step_goes_on(outputs, monkeypatch):
    from kf_estimator.nodes.outputs import RCLError

    node, out, counters = outputs
    refused = out.predicted[0]
    monkeypatch.setattr(out, "subscribers", {key: 1 for key in out.subscribers})
    monkeypatch.setattr(out, "count_subscribers", lambda: setattr(out, "_listened", len(out.subscribers)))
    sent = []

    def publish(self, msg):
        if self is refused:
            raise RCLError("Failed to publish: cannot publish data")
        sent.append(self.topic_name)

    from rclpy.publisher import Publisher
    monkeypatch.setattr(Publisher, "publish", publish)
    out.publish_step(1, result(corrected=True), np.zeros(2))
    out.publish_step(2, result(corrected=True), np.zeros(2))
    assert counters.publish_errors == 2 and len(sent) == 2 * 8


def _value(msg):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray

    if isinstance(msg, JointState):
        value = msg.velocity[0] if len(msg.velocity) else msg.position[1]
        return value, msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, msg.header.frame_id
    if isinstance(msg, Float64MultiArray):
        return list(msg.data)
    assert isinstance(msg, Float64)
    return msg.data
