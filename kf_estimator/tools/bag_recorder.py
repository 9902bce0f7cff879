"""``bag_recorder OUT [--topics T... | --all] [--duration S] [--ros-args ...]``: record a rosbag2 folder.

``bag_recorder --reindex BAG`` rebuilds the metadata.yaml of an sqlite3 bag from its database.

Like ``ros2 bag record``: subscribes to the topics as they appear (raw CDR, never
deserialised), with a QoS matching their publishers (reliable when every publisher is
reliable, else best effort; transient-local when every publisher is), and writes every
message with its receive time (node clock) via rosbags, spun by
:func:`~kf_estimator.nodes.executor.make_executor` (``KF_ESTIMATOR_EXECUTOR``). SIGINT/SIGTERM
or the end of ``--duration`` close the bag cleanly. Any installed message type is recorded: its
definition comes from rosbags' type store or, for a type rosbags lacks, from the installed
package's own ``.msg`` file (:class:`~kf_estimator.data.msgtypes.TypeCatalog`).

The sqlite3 storage (the default) survives a kill: every ``--checkpoint`` seconds the recorder
commits what it wrote and updates metadata.yaml (:mod:`~kf_estimator.tools.bag_index`), so a
SIGKILL loses at most the last interval. mcap is written on close only: a killed mcap recording
cannot be read.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from .bag_index import BagIndexError, Checkpoints, reindex
from .ros_env import init_ros, qos_to_rosbags, split_ros_args, stop_event

PROG = "bag_recorder"
SKIP_ALL = ("/rosout", "/parameter_events")
#: seconds between two commits of an sqlite3 recording (what a kill can lose)
CHECKPOINT_S = 0.5


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command line (without ROS arguments)."""
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", help="rosbag2 folder to create (must not exist)")
    p.add_argument("--reindex", metavar="BAG", help="rebuild BAG/metadata.yaml from its sqlite3 database "
                   "(after a recorder was killed) and exit")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--topics", nargs="+", metavar="T", help="topics to record")
    what.add_argument("-a", "--all", action="store_true", help="every topic (except /rosout, /parameter_events)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("-s", "--storage", choices=("sqlite3", "mcap"), default="sqlite3",
                   help="storage plugin (sqlite3 survives a kill; mcap is written on close only)")
    p.add_argument("--checkpoint", type=float, default=CHECKPOINT_S, metavar="S",
                   help=f"sqlite3: commit and update metadata.yaml every S seconds (default {CHECKPOINT_S})")
    args = p.parse_args(list(argv))
    if args.reindex is not None:
        if args.out is not None or args.topics or args.all:
            p.error("--reindex BAG takes no other arguments")
        return args
    if args.out is None or not (args.topics or args.all):
        p.error("expected OUT and one of --topics T... / --all (or --reindex BAG)")
    if not args.checkpoint > 0:
        p.error(f"--checkpoint must be > 0 s, found {args.checkpoint}")
    if args.duration is not None and args.duration <= 0:
        p.error(f"--duration must be > 0 s, found {args.duration}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``bag_recorder``; returns the exit code."""
    own, ros_args = split_ros_args(sys.argv[1:] if argv is None else argv)
    args = parse_args(own)
    if args.reindex is not None:
        try:
            doc = reindex(args.reindex)["rosbag2_bagfile_information"]
        except BagIndexError as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr)
            return 2
        print(f"{PROG}: reindexed {args.reindex}: {doc['message_count']} messages on "
              f"{len(doc['topics_with_message_count'])} topics", flush=True)
        return 0
    out = Path(args.out)
    if out.exists():
        print(f"{PROG}: error: {out} exists (choose a new folder)", file=sys.stderr)
        return 2
    from rosbags.rosbag2 import StoragePlugin, Writer

    if not init_ros(PROG, ros_args):
        return 2
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from ..data.msgtypes import default_catalog
    from ..nodes.executor import ExecutorChoiceError, make_executor
    from ..nodes.messages import MessageTypeError, import_type

    try:
        executor, _ = make_executor()
    except ExecutorChoiceError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        rclpy.shutdown()
        return 2
    stop = stop_event()
    catalog = default_catalog()   # rosbags' definitions and the installed packages' own
    plugin = StoragePlugin.MCAP if args.storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer(out, version=8, storage_plugin=plugin)
    writer.open()
    checkpoints = Checkpoints(writer) if plugin == StoragePlugin.SQLITE3 else None
    if checkpoints is None:
        print(f"{PROG}: note: mcap is written on close only; a killed recorder leaves no readable bag "
              "(sqlite3 survives a kill)", flush=True)
    node = rclpy.create_node("bag_recorder")
    executor.add_node(node)
    subs: dict[str, Any] = {}
    counts: dict[str, int] = {}
    refused: set[str] = set()

    def subscribe(topic: str, type_name: str) -> None:
        infos = node.get_publishers_info_by_topic(topic)
        if not infos:
            return
        reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                         reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
        try:
            cls = import_type(type_name)
            catalog.ensure(type_name)
            conn = writer.add_connection(topic, type_name, typestore=catalog.store,
                                         offered_qos_profiles=[qos_to_rosbags(infos[0].qos_profile)])
        except (MessageTypeError, Exception) as exc:  # unknown type: not recordable, say so once
            if topic not in refused:
                refused.add(topic)
                print(f"{PROG}: cannot record {topic} ({type_name}): {exc}", file=sys.stderr, flush=True)
            return

        def on_raw(data: bytes, c: Any = conn, t: str = topic) -> None:
            writer.write(c, node.get_clock().now().nanoseconds, data)
            counts[t] += 1

        counts[topic] = 0
        subs[topic] = node.create_subscription(cls, topic, on_raw, qos, raw=True)
        print(f"{PROG}: recording {topic} ({type_name})", flush=True)

    def discover() -> None:
        for topic, types in node.get_topic_names_and_types():
            if topic in subs or topic in refused:
                continue
            if args.all and topic in SKIP_ALL:
                continue
            if args.all or topic in args.topics:
                subscribe(topic, types[0])

    t_end = None if args.duration is None else time.monotonic() + args.duration
    last_discovery = last_checkpoint = 0.0
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            if time.monotonic() - last_discovery > 0.1:
                discover()
                last_discovery = time.monotonic()
            if checkpoints is not None and time.monotonic() - last_checkpoint > args.checkpoint:
                checkpoints.commit()   # nothing to do (and no CPU used) while no message arrives
                last_checkpoint = time.monotonic()
            executor.spin_once(timeout_sec=0.02)
        # drain what is already queued: until 0.25 s pass without a message (at most 5 s)
        drain_end, quiet = time.monotonic() + 5.0, time.monotonic()
        while time.monotonic() < drain_end and time.monotonic() - quiet < 0.25:
            before = sum(counts.values())
            executor.spin_once(timeout_sec=0.01)
            if sum(counts.values()) != before:
                quiet = time.monotonic()
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        writer.close()
    total = sum(counts.values())
    print(f"{PROG}: wrote {total} messages to {out}", flush=True)
    for topic in sorted(counts):
        print(f"{PROG}:   {topic}: {counts[topic]}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
