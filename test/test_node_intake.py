"""The intake part of the nodes without a running node: topic groups, reading and checking one
message (rclpy's message classes, no ROS context), and the silent-topic rule of the arrivals."""
from __future__ import annotations

import math

import pytest

from kf_estimator.data.channels import parse_channel
from kf_estimator.nodes.errors import StartupError
from kf_estimator.nodes.intake import Arrivals, Rejected, read_message, topic_groups

TORQUE, JOINTS = "/arm/torque", "/arm/joints"


def groups():
    ins = [parse_channel(f"{TORQUE}:wrench.torque.z")]
    outs = [parse_channel(f"{JOINTS}:velocity[0]"), parse_channel(f"{JOINTS}:position[1]")]
    return topic_groups(ins, outs, [])


def joints(velocity, position, sec=10, nanosec=5, frame="base"):
    from sensor_msgs.msg import JointState

    msg = JointState(velocity=list(velocity), position=list(position))
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.header.frame_id = frame
    return msg


def no_clock() -> int:
    raise AssertionError("a stamped message must not read the clock")


def test_topic_groups_collect_the_channels_of_one_topic_in_model_order():
    g = groups()
    assert list(g) == [TORQUE, JOINTS]
    assert g[TORQUE].type_name == "geometry_msgs/msg/WrenchStamped" and [i for i, _ in g[TORQUE].inputs] == [0]
    assert [i for i, _ in g[JOINTS].outputs] == [0, 1] and g[JOINTS].inputs == [] and g[JOINTS].joint_state
    with pytest.raises(StartupError, match="parameter 'inputs'/'outputs'"):
        topic_groups([parse_channel(f"{TORQUE}:wrench.torque.z")], [], [f"{TORQUE}:std_msgs/msg/Float64"])


def test_a_good_message_gives_its_stamp_values_and_frame():
    g = groups()[JOINTS]
    stamp, payload, n_bad = read_message(g, joints([1.5, 0.0], [0.0, -2.0]), no_clock)
    assert stamp == 10 * 1_000_000_000 + 5 and n_bad == 0
    assert payload.group is g and payload.inputs == [] and payload.outputs == [(0, 1.5), (1, -2.0)]
    assert g.frame_id == "base"
    read_message(g, joints([1.0, 0.0], [0.0, 1.0], frame="other"), no_clock)
    assert g.frame_id == "base"   # the first stamped message's frame is kept


def test_non_finite_values_are_dropped_and_an_all_non_finite_message_rejected():
    g = groups()[JOINTS]
    _, payload, n_bad = read_message(g, joints([math.nan, 0.0], [0.0, 3.0]), no_clock)
    assert n_bad == 1 and payload.outputs == [(1, 3.0)]
    with pytest.raises(Rejected) as info:
        read_message(g, joints([math.inf, 0.0], [0.0, math.nan]), no_clock)
    assert info.value.reason == "non_finite"


@pytest.mark.parametrize("msg_args, reason", [
    (dict(velocity=[1.0], position=[0.0, 1.0]), "bad_length"),       # JointState arrays disagree
    (dict(velocity=[], position=[]), "missing_field"),               # velocity[0] absent
    (dict(velocity=[1.0, 0.0], position=[0.0, 1.0], sec=0, nanosec=0), "bad_stamp"),
])
def test_rejections_carry_the_reason_they_are_counted_under(msg_args, reason):
    with pytest.raises(Rejected) as info:
        read_message(groups()[JOINTS], joints(**msg_args), no_clock)
    assert info.value.reason == reason and str(info.value)


def test_an_unstamped_message_takes_the_clock_time():
    from std_msgs.msg import Float64

    g = topic_groups([], [parse_channel("/level:data")], [])["/level"]
    assert not g.stamped
    stamp, payload, _ = read_message(g, Float64(data=2.5), lambda: 123)
    assert stamp == 123 and payload.outputs == [(0, 2.5)]
    with pytest.raises(Rejected, match="the node clock has not started"):
        read_message(g, Float64(data=2.5), lambda: 0)


def test_a_topic_is_silent_after_flush_timeout_without_a_message():
    a = Arrivals(["a", "b"], flush_timeout=0.5)
    assert a.silent(100.0) == []                 # no timeline yet
    a.arrived("a", 10.0)
    assert a.silent(10.4) == []
    assert a.silent(10.5) == ["a", "b"]          # b never delivered: counted from the timeline start
    a.arrived("a", 10.6)
    assert a.silent(10.7) == ["b"]
    a.arrived("b", 10.8)
    assert a.silent(10.9) == []
    assert a.silent(11.2) == ["a"]
    assert a.silent(11.3) == ["a", "b"]
    a.new_timeline(None)
    a.arrived("b", 20.0)
    assert a.start == 20.0 and a.silent(20.4) == []
    a.arrived("b", 20.3)
    assert a.silent(20.6) == ["a"]   # a's last message is from the old timeline: counted from 20.0


def test_flush_timeout_zero_never_silences():
    a = Arrivals(["a"], flush_timeout=0.0)
    a.arrived("a", 1.0)
    assert a.silent(1e6) == []
