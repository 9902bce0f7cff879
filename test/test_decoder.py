"""The nodes' CDR decoder: rosbags' reader where its layout is the installed rclpy class's, else rclpy's.

Oracle: rclpy's own deserialize_message of the same bytes (and rosbags' serializer for
big-endian bytes).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from kf_estimator.data.channels import parse_channel, read_channel
from kf_estimator.nodes.messages import Decoder, import_type, typestore


def _populated(type_name: str):
    """An rclpy message of ``type_name`` with distinct values in the fields the channels read."""
    cls = import_type(type_name)
    m = cls()
    if hasattr(m, "header"):
        m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 1_700_000_123, 456_789, "base_link_frd"
    if type_name.endswith("JointState"):
        m.name, m.position, m.velocity, m.effort = ["j1", "j2"], [0.5, -1.5], [2.25, 3.5], []
    elif type_name.endswith("Imu"):
        m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = 0.1, -0.2, 0.3, 0.9
        m.linear_acceleration.y, m.angular_velocity.z = -9.5, 0.125
        m.orientation_covariance[4] = 0.01
    elif type_name.endswith("WrenchStamped"):
        m.wrench.torque.z, m.wrench.force.x = -0.0357, 4.0
    elif type_name.endswith("PointStamped"):
        m.point.y = 12.5
    elif type_name.endswith("PoseStamped"):
        m.pose.position.y, m.pose.orientation.w = -3.25, 1.0
    elif type_name.endswith("TwistStamped"):
        m.twist.linear.y = 0.75
    elif type_name.endswith("Vector3Stamped"):
        m.vector.y = 1e-300
    elif type_name.endswith("Float64"):
        m.data = math.pi
    elif type_name.endswith("msg/Twist"):
        m.linear.x, m.angular.z = 0.5, -0.25
    elif type_name.endswith("Odometry"):
        m.child_frame_id = "base_link"
        m.pose.pose.orientation.z, m.pose.pose.orientation.w = math.sin(0.3), math.cos(0.3)
        m.twist.twist.linear.x, m.twist.twist.linear.y = 1.25, -0.5
        m.twist.covariance[35] = 0.04
    elif type_name.endswith("Float64MultiArray"):
        m.data = [1.5, -2.5, 3.5]
    return m


CHANNELS = {
    "sensor_msgs/msg/JointState": ["/t:velocity[1]", "/t:position[0]"],
    "sensor_msgs/msg/Imu": ["/t:linear_acceleration.y", "/t:angular_velocity.z", "/t:linear_acceleration.y@world"],
    "geometry_msgs/msg/WrenchStamped": ["/t:wrench.torque.z", "/t:wrench.force.x"],
    "geometry_msgs/msg/PointStamped": ["/t:point.y"],
    "geometry_msgs/msg/PoseStamped": ["/t:pose.position.y"],
    "geometry_msgs/msg/TwistStamped": ["/t:twist.linear.y"],
    "geometry_msgs/msg/Vector3Stamped": ["/t:vector.y"],
    "std_msgs/msg/Float64": ["/t:data"],
    "geometry_msgs/msg/Twist": ["/t:linear.x", "/t:angular.z"],
    "nav_msgs/msg/Odometry": ["/t:twist.twist.linear.x", "/t:twist.covariance[35]", "/t:twist.twist.linear.y@world"],
    "std_msgs/msg/Float64MultiArray": ["/t:data[1]", "/t:data[2]"],
}


@pytest.mark.parametrize("type_name", sorted(CHANNELS))
def test_every_type_is_read_by_rosbags_with_rclpys_values(type_name):
    """rclpy's bytes (with the bytes its serialize_message may append) read by rosbags give the
    values, stamp and frame rclpy's own deserialisation gives."""
    d = Decoder(type_name, import_type(type_name))
    assert d.kind == "rosbags"
    raw = serialize_message(_populated(type_name))
    ours, ref = d(raw), deserialize_message(raw, import_type(type_name))
    assert d.kind == "rosbags"
    for text in CHANNELS[type_name]:
        ch = parse_channel(text)
        assert read_channel(ours, ch) == read_channel(ref, ch), text
    if hasattr(ref, "header"):
        assert (ours.header.stamp.sec, ours.header.stamp.nanosec, ours.header.frame_id) == (
            ref.header.stamp.sec, ref.header.stamp.nanosec, ref.header.frame_id)
    if type_name.endswith("JointState"):
        assert list(ours.name) == ["j1", "j2"] and len(ours.effort) == 0
    if type_name.endswith("Imu"):
        np.testing.assert_array_equal(ours.orientation_covariance, ref.orientation_covariance)


def test_big_endian_cdr_is_read_too():
    store = typestore()
    ref = _populated("geometry_msgs/msg/WrenchStamped")
    le = Decoder("geometry_msgs/msg/WrenchStamped", type(ref))(serialize_message(ref))
    be_bytes = store.serialize_cdr(le, "geometry_msgs/msg/WrenchStamped", little_endian=False)
    assert be_bytes[:2] == b"\x00\x00"
    be = Decoder("geometry_msgs/msg/WrenchStamped", type(ref))(be_bytes)
    assert be.wrench.torque.z == ref.wrench.torque.z and be.header.frame_id == ref.header.frame_id


def test_a_layout_rosbags_does_not_share_uses_rclpy():
    """A class whose fields are not rosbags' for that type name (here: Imu's class under the
    JointState name), or rclpy asked for: rclpy's deserialisation."""
    imu = import_type("sensor_msgs/msg/Imu")
    assert Decoder("sensor_msgs/msg/JointState", imu).kind == "rclpy"
    assert Decoder("no_such_pkg/msg/Thing", imu).kind == "rclpy"
    d = Decoder("sensor_msgs/msg/Imu", imu, rosbags=False)
    raw = serialize_message(_populated("sensor_msgs/msg/Imu"))
    assert d.kind == "rclpy" and type(d(raw)) is imu and d(raw).linear_acceleration.y == -9.5


def test_bytes_that_are_not_plain_cdr_switch_to_rclpy_for_good():
    """Another encapsulation (XCDR2 here) is left to rclpy, which the middleware's bytes are for:
    the decoder then stays with rclpy."""
    cls = import_type("std_msgs/msg/Float64")
    d = Decoder("std_msgs/msg/Float64", cls)
    raw = serialize_message(_populated("std_msgs/msg/Float64"))
    other = b"\x00\x07" + raw[2:]
    ref = deserialize_message(other, cls).data
    for _ in range(Decoder.SWITCH_AFTER - 1):   # rclpy reads each, the fast reader is kept for a while
        assert d(other).data == ref and d.kind == "rosbags"
    assert d(other).data == ref
    assert d.kind == "rclpy"
    assert type(d(raw)) is cls and d(raw).data == math.pi


def test_malformed_bytes_raise_malformed_and_keep_the_fast_reader():
    """Bytes neither reader can read (truncated, garbage) are refused one by one; the topic keeps
    the fast reader for its well-formed messages."""
    from kf_estimator.nodes.messages import Malformed

    cls = import_type("sensor_msgs/msg/JointState")
    d = Decoder("sensor_msgs/msg/JointState", cls)
    assert d.kind == "rosbags"
    raw = serialize_message(_populated("sensor_msgs/msg/JointState"))
    for bad in [raw[:10], b"\x00\x01\x00\x00" + b"\xff" * 40, b""] * 10:
        with pytest.raises(Malformed, match="no CDR sensor_msgs/msg/JointState"):
            d(bad)
    assert d.kind == "rosbags"
    assert list(d(raw).velocity) == list(deserialize_message(raw, cls).velocity)
