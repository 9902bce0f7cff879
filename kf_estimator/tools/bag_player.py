"""``bag_player BAG [options] [--ros-args ...]``: replay a rosbag2 folder (sqlite3 or mcap) on ROS 2.

Like ``ros2 bag play``: every message is published as its recorded raw CDR bytes (read with
rosbags, never deserialised) on its recorded topic, with the recorded QoS where the bag has
one (else reliable, keep-all), paced by the recorded log times divided by ``--rate``.

``--rate 0`` plays as fast as possible without losing a message: it waits for matched
subscribers (``--wait-for-subscribers``, at least 1) and uses reliable delivery with keep-all
history, then waits until every subscriber acknowledged everything. At exit it prints the
number of messages sent per topic.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

from ..nodes.transport import fast_acknowledgements
from .ros_env import init_ros, qos_from_rosbags, split_ros_args, stop_event

PROG = "bag_player"


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command line (without ROS arguments)."""
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("bag", help="rosbag2 folder (or .db3 / .mcap file)")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="playback rate (0: as fast as possible, lossless)")
    p.add_argument("-l", "--loop", action="store_true", help="replay until stopped")
    p.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    p.add_argument("--topics", nargs="+", default=None, metavar="T", help="only these topics")
    p.add_argument("--remap", nargs="+", default=[], metavar="FROM:=TO", help="publish topic FROM as TO")
    p.add_argument("--clock", nargs="?", type=float, const=40.0, default=None, metavar="HZ",
                   help="publish /clock at HZ (default 40) with the bag time")
    p.add_argument("-d", "--delay", type=float, default=0.0, metavar="S", help="sleep S seconds before playing")
    p.add_argument("-w", "--wait-for-subscribers", type=int, default=0, metavar="N",
                   help="wait until every topic has N subscribers (rate 0: at least 1)")
    p.add_argument("--wait-timeout", type=float, default=30.0, metavar="S",
                   help="give up waiting for subscribers / acknowledgements after S seconds")
    args = p.parse_args(list(argv))
    if args.rate < 0:
        p.error(f"--rate must be >= 0, found {args.rate}")
    if args.clock is not None and args.clock <= 0:
        p.error(f"--clock must be > 0 Hz, found {args.clock}")
    for rule in args.remap:
        if ":=" not in rule:
            p.error(f"--remap {rule!r}: expected FROM:=TO")
    return args


def _sleep_until(target: float, stop: object, tick: object) -> None:
    """Sleep until monotonic ``target`` (calling ``tick()`` every <= 5 ms); returns early on stop."""
    while not stop.is_set():
        now = time.monotonic()
        if now >= target:
            return
        tick()
        time.sleep(min(target - now, 0.005))


#: at --rate 0, messages published before waiting for every subscriber's acknowledgements
LOSSLESS_LEAD = 100


def _publish(pub: object, data: bytes, lossless: bool, stop: object) -> None:
    """Publish raw CDR bytes; at --rate 0 a publish refused on a full writer history is retried
    after the subscribers acknowledged (nothing is dropped)."""
    from rclpy.duration import Duration
    from rclpy.impl.implementation_singleton import rclpy_implementation as impl

    while True:
        try:
            pub.publish(data)
            return
        except impl.RCLError:
            if not lossless or stop.is_set():
                raise
            pub.wait_for_all_acked(Duration(seconds=1))


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``bag_player``; returns the exit code."""
    own, ros_args = split_ros_args(sys.argv[1:] if argv is None else argv)
    args = parse_args(own)
    from rosbags.rosbag2 import Reader

    try:
        reader = Reader(Path(args.bag))
        reader.open()
    except Exception as exc:
        print(f"{PROG}: error: cannot open bag {args.bag}: {exc}", file=sys.stderr)
        return 2
    conns = [c for c in reader.connections if args.topics is None or c.topic in args.topics]
    if not conns:
        have = sorted({c.topic for c in reader.connections})
        print(f"{PROG}: error: no topic of {args.topics} in {args.bag} (it has {have})", file=sys.stderr)
        return 2
    remap = dict(rule.split(":=", 1) for rule in args.remap)
    lossless = args.rate == 0
    wait_n = max(args.wait_for_subscribers, 1 if lossless else 0)

    # at --rate 0 the lead is bounded by acknowledgements every LOSSLESS_LEAD messages: each wait
    # costs about one heartbeat (20 ms capped the replay at ~5,000 messages/s, measured)
    fast_acknowledgements(0.002 if lossless else 0.02)
    if not init_ros(PROG, ros_args):
        return 2
    import rclpy
    from rclpy.duration import Duration
    from rosgraph_msgs.msg import Clock

    from ..nodes.messages import MessageTypeError, import_type

    stop = stop_event()
    node = rclpy.create_node("bag_player")
    counts: dict[str, int] = {}
    try:
        publishers = {}
        for c in conns:
            topic = remap.get(c.topic, c.topic)
            if topic in publishers:
                publishers[c.id] = publishers[topic]
                continue
            try:
                cls = import_type(c.msgtype)
            except MessageTypeError as exc:
                print(f"{PROG}: error: topic {c.topic}: {exc}", file=sys.stderr)
                return 2
            profiles = getattr(c.ext, "offered_qos_profiles", None) or []
            qos = qos_from_rosbags(profiles[0] if profiles else None, lossless=lossless)
            publishers[c.id] = publishers[topic] = (topic, node.create_publisher(cls, topic, qos))
            counts.setdefault(topic, 0)
        by_id = {c.id: publishers[c.id] for c in conns}
        unique = {topic: pub for topic, pub in (by_id[c.id] for c in conns)}
        clock_pub = node.create_publisher(Clock, "/clock", 10) if args.clock else None

        if args.delay > 0:
            _sleep_until(time.monotonic() + args.delay, stop, lambda: None)
        if wait_n:
            deadline = time.monotonic() + args.wait_timeout
            while not stop.is_set() and any(p.get_subscription_count() < wait_n for p in unique.values()):
                if time.monotonic() > deadline:
                    missing = [t for t, p in unique.items() if p.get_subscription_count() < wait_n]
                    print(f"{PROG}: error: no {wait_n} subscriber(s) on {missing} after {args.wait_timeout:g} s",
                          file=sys.stderr)
                    return 1
                time.sleep(0.01)
        if lossless:
            for topic in unique:
                lossy = [i for i in node.get_subscriptions_info_by_topic(topic)
                         if i.qos_profile.reliability == rclpy.qos.ReliabilityPolicy.BEST_EFFORT]
                if lossy:
                    print(f"{PROG}: warning: {topic}: {len(lossy)} best-effort subscriber(s) may lose messages at "
                          "--rate 0 (make them reliable, e.g. kalman_node -p qos:=reliable)", file=sys.stderr)

        start = reader.start_time + int(round(args.start_offset * 1e9))
        t_wall0 = time.monotonic()
        state = {"clock_wall": 0.0, "clock_bag": None, "bag0": start, "wall0": t_wall0}

        def publish_clock(bag_ns: int) -> None:
            if clock_pub is None:
                return
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
            clock_pub.publish(msg)

        def tick() -> None:  # clock while sleeping between messages (rate > 0)
            if clock_pub is None:
                return
            now = time.monotonic()
            if now - state["clock_wall"] >= 1.0 / args.clock:
                state["clock_wall"] = now
                publish_clock(state["bag0"] + int((now - state["wall0"]) * args.rate * 1e9))

        sent = 0
        while not stop.is_set():
            state["wall0"] = time.monotonic()
            for conn, stamp, raw in reader.messages(connections=conns, start=start):
                if stop.is_set():
                    break
                if args.rate > 0:
                    _sleep_until(state["wall0"] + (stamp - start) / 1e9 / args.rate, stop, tick)
                    if stop.is_set():
                        break
                elif clock_pub is not None and (state["clock_bag"] is None
                                                or stamp - state["clock_bag"] >= 1e9 / args.clock):
                    state["clock_bag"] = stamp
                    publish_clock(stamp)
                topic, pub = by_id[conn.id]
                _publish(pub, bytes(raw), lossless, stop)
                counts[topic] += 1
                sent += 1
                if lossless and sent % LOSSLESS_LEAD == 0:
                    # bound the lead over the subscribers: a keep-all writer history that fills
                    # makes publish fail (measured on the 41,700-message UAV bag), and a long lead
                    # skews the topics against each other
                    for p_ in unique.values():
                        p_.wait_for_all_acked(Duration(seconds=args.wait_timeout))
            if not args.loop:
                break
        elapsed = time.monotonic() - t_wall0
        reliable = [p for p in unique.values() if p.qos_profile.reliability == rclpy.qos.ReliabilityPolicy.RELIABLE]
        deadline = time.monotonic() + args.wait_timeout
        while reliable and time.monotonic() < deadline:  # until every subscriber acknowledged everything
            reliable = [p for p in reliable if not p.wait_for_all_acked(Duration(nanoseconds=0))]
            if reliable:
                time.sleep(0.005)
        print(f"{PROG}: sent {sent} messages from {args.bag} in {elapsed:.3f} s (rate {args.rate:g})", flush=True)
        for topic in sorted(counts):
            print(f"{PROG}:   {topic}: {counts[topic]}", flush=True)
        return 0
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        reader.close()


if __name__ == "__main__":
    raise SystemExit(main())
