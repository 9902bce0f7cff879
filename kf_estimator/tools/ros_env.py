"""What the command-line tools share: ROS argument split, ROS start-up, stop signals, QoS mapping.

The DDS settings the nodes also use (fast acknowledgements) live in :mod:`kf_estimator.nodes.transport`:
the tools import the nodes, never the other way.
"""
from __future__ import annotations

import signal
import sys
import threading
from typing import Sequence

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(tool arguments, ROS arguments) of ``argv`` without the program name.

    Everything from ``--ros-args`` on (to an optional ``--``) is for ROS.
    """
    args = list(argv)
    if "--ros-args" not in args:
        return args, []
    i = args.index("--ros-args")
    rest = args[i:]
    end = rest.index("--") if "--" in rest else len(rest)
    return args[:i] + rest[end + 1:], rest[:end]


def init_ros(prog: str, ros_args: Sequence[str]) -> bool:
    """rclpy.init with ``ros_args`` and no rclpy signal handlers; prints one error line on failure."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    try:
        rclpy.init(args=[prog, *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        text = str(exc).strip().splitlines()
        print(f"{prog}: error: cannot start ROS: {text[0] if text else type(exc).__name__}", file=sys.stderr)
        return False
    return True


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM (handlers installed now)."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def qos_from_rosbags(profile: object | None, *, lossless: bool = False) -> QoSProfile:
    """An rclpy QoSProfile from a rosbags ``Qos`` (recorded offered QoS); None -> reliable keep-all.

    Reliability and durability are the recorded ones; a reliable topic gets keep-all history
    (a writer-side setting that does not change matching) so that no message is overwritten
    before its subscribers have it. ``lossless`` forces reliable delivery with keep-all history.
    """
    if profile is None or lossless:
        durability = DurabilityPolicy.VOLATILE
        if profile is not None and profile.durability.value == DurabilityPolicy.TRANSIENT_LOCAL.value:
            durability = DurabilityPolicy.TRANSIENT_LOCAL
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                          durability=durability)
    reliability = ReliabilityPolicy(profile.reliability.value)
    if reliability not in (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT):
        reliability = ReliabilityPolicy.RELIABLE
    durability = DurabilityPolicy(profile.durability.value)
    if durability not in (DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL):
        durability = DurabilityPolicy.VOLATILE
    if profile.history.value == HistoryPolicy.KEEP_ALL.value or reliability == ReliabilityPolicy.RELIABLE:
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=reliability, durability=durability)
    depth = int(profile.depth) if int(profile.depth) > 0 else 1000
    return QoSProfile(depth=depth, reliability=reliability, durability=durability)


def qos_to_rosbags(profile: QoSProfile) -> object:
    """A rosbags ``Qos`` (for bag metadata) from an rclpy QoSProfile."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def t(d: object) -> QosTime:
        ns = int(getattr(d, "nanoseconds", 0))
        if ns <= 0 or ns >= 2**63 - 1:
            return QosTime(sec=2147483647, nsec=4294967295)
        return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    return Qos(
        history=QosHistory(int(profile.history.value)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability.value)),
        durability=QosDurability(int(profile.durability.value)),
        deadline=t(profile.deadline),
        lifespan=t(profile.lifespan),
        liveliness=QosLiveliness(int(profile.liveliness.value)),
        liveliness_lease_duration=t(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )
