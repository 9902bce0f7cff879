"""DDS settings the nodes and tools share: fast acknowledgements and the nodes' QoS profiles."""
from __future__ import annotations

import atexit
import os
import tempfile

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions, QoSPolicyKind

FAST_ACK_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <data_writer profile_name="kf_estimator_fast_ack" is_default_profile="true">
      <times><heartbeat_period><sec>0</sec><nanosec>{nanosec}</nanosec></heartbeat_period></times>
    </data_writer>
  </profiles>
</dds>
"""


def fast_acknowledgements(heartbeat_s: float = 0.02) -> None:
    """Fast DDS: a writer heartbeat of ``heartbeat_s`` seconds (< 1; Fast DDS default 3 s), so that
    waiting for acknowledgements (the player's bounded lead at --rate 0, the end of a lossless
    replay, a node's exit) and the repair of a sample the transport dropped take about one
    heartbeat. Call before rclpy.init; keeps a user's own
    FASTDDS_DEFAULT_PROFILES_FILE and does nothing for another RMW."""
    if os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE") or "fastrtps" not in os.environ.get(
            "RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"):
        return
    if not 0.0 < heartbeat_s < 1.0:
        raise ValueError(f"heartbeat_s: expected seconds in (0, 1), found {heartbeat_s!r}")
    fd, path = tempfile.mkstemp(prefix="kf_estimator_fastdds_", suffix=".xml")
    with os.fdopen(fd, "w") as fh:
        fh.write(FAST_ACK_PROFILE.format(nanosec=int(round(heartbeat_s * 1e9))))
    atexit.register(os.unlink, path)
    os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] = path


def output_qos(depth: int) -> QoSProfile:
    """The nodes' publishers: reliable, volatile, a ``depth`` history (0: keep all)."""
    if depth == 0:
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def input_qos(kind: str, depth: int) -> QoSProfile:
    """The nodes' subscriptions: ``kind`` ``sensor_data`` = best effort (rclpy's sensor-data
    profile) with a ``depth`` history instead of 5, so a briefly busy node does not drop; or
    ``reliable`` (:func:`output_qos`)."""
    qos = output_qos(depth)
    if kind == "sensor_data":
        qos.reliability = qos_profile_sensor_data.reliability
        qos.durability = qos_profile_sensor_data.durability
    return qos


def qos_overrides() -> QoSOverridingOptions:
    """The QoS policies a user may override per topic in the ROS convention, e.g.
    ``qos_overrides./robot_arm/joint_states.subscription.reliability: reliable`` (read-only
    parameters declared when the subscription or publisher is made; they win over ``qos`` /
    ``qos_depth``)."""
    return QoSOverridingOptions(policy_kinds=(QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH,
                                              QoSPolicyKind.RELIABILITY, QoSPolicyKind.DURABILITY))


def service_qos() -> QoSProfile:
    """The nodes' services: reliable, keep all, so that no request is dropped from a full
    history while the node works through a backlog of messages."""
    return output_qos(0)
