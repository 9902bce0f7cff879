"""One node under test in its own process, instrumented from outside its code (items 2, 3, 5).

``python bench/node_host.py --node {echo,sink,kalman,pf,ekf,ukf} --expect N --out RESULT.json
[--topic TOPIC:pkg/msg/Type ...] [--param NAME=YAML ...] [--record] [--executor KIND] [--bag BAG]``

The node (echo or estimator alike) is spun by the executor its console script would use
(:func:`kf_estimator.nodes.executor.make_executor`; ``--executor`` auto / events / single_threaded,
default: ``KF_ESTIMATOR_EXECUTOR`` or auto), with spin_once as there. A subclass (kalman/pf/...),
the bare echo node (subscribe, publish the same message object on ``/echo<topic>``) or the sink (raw
subscriptions whose callback does nothing: what rclpy alone costs per received message, and how fast
a player can feed anything) records, per subscription callback, the steady-clock time at entry and
at return; latency = return of the last publish of a step (or of the echo) - entry of the callback
that released it; idle = time in executor spins that ran no subscription callback (the node waiting
for data); CPU = process CPU time (all threads) from the first message to the end, so messages per
CPU second compares nodes independently of how fast the player feeds them. RSS
(``/proc/self/statm``) is sampled every 1000 messages and the peak is VmHWM of
``/proc/self/status``. It stops once ``--expect`` messages were received (then flushes the reorder
buffer) or after ``--timeout`` seconds; ``--record`` keeps the published prediction / innovation /
std per step (stamp ns) for the identity checks. ``--bag`` feeds a bag in this process (the
``replay`` command's ``feed_bag``: deserialised messages handed to the node's subscription
callbacks) instead of waiting for a player.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

from kf_estimator.yamlio import load_yaml_text

PAGE = os.sysconf("SC_PAGE_SIZE")
RSS_EVERY = 1000


def peak_rss_mb() -> float:
    """Peak resident set size of this process image in MB (VmHWM, in KiB: ru_maxrss would include
    the parent's peak from before the exec)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e6
    return float("nan")


def rss_mb() -> float:
    """Resident set size of this process in MB."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * PAGE / 1e6


class Probe:
    """Callback times, latencies, RSS samples and (optionally) the published values."""

    def __init__(self, record: bool, expect: int) -> None:
        self.n = 0
        self.first: int | None = None
        self.last_end = 0
        self.busy = 0
        self.t_in: int | None = None
        self.latency = np.full(expect, -1, dtype=np.int64)   # written now: the probe must not grow the RSS
        self.n_lat = 0
        self.rss: list[tuple[int, float]] = []   # one entry per RSS_EVERY messages (240 for 240,000)
        self.record = record
        self.steps: list[list[float]] = []
        self.cpu0 = 0.0

    def enter(self) -> None:
        t = time.perf_counter_ns()
        if self.first is None:
            self.first = t
            self.cpu0 = time.process_time()
        self.t_in = t
        self.n += 1

    def leave(self) -> None:
        t = time.perf_counter_ns()
        self.busy += t - self.t_in
        self.last_end = t
        self.t_in = None
        if self.n % RSS_EVERY == 0:
            self.rss.append((self.n, rss_mb()))

    def published(self) -> None:
        if self.t_in is not None and self.n_lat < self.latency.size:
            self.latency[self.n_lat] = time.perf_counter_ns() - self.t_in
            self.n_lat += 1


def peer_qos() -> Any:
    """The peers' QoS: reliable keep-all, as the estimator nodes' under the bench's params."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)


def sink_node(topics: list[tuple[str, str]], probe: Probe, context: Any) -> Any:
    """Raw (CDR bytes) reliable keep-all subscriptions whose callback only records its times."""
    from rclpy.node import Node

    from kf_estimator.nodes.messages import import_type

    node = Node("sink_node", context=context)
    qos = peer_qos()

    def cb(_: bytes) -> None:
        probe.enter()
        probe.leave()

    for topic, type_name in topics:
        node.create_subscription(import_type(type_name), topic, cb, qos, raw=True)
    return node


def echo_node(topics: list[tuple[str, str]], probe: Probe, context: Any) -> Any:
    """The bare rclpy echo node: for each topic, subscribe and publish the same message object."""
    from rclpy.node import Node

    from kf_estimator.nodes.messages import import_type

    node = Node("echo_node", context=context)
    qos = peer_qos()
    for topic, type_name in topics:
        cls = import_type(type_name)
        pub = node.create_publisher(cls, f"/echo{topic}", qos)

        def cb(msg: Any, pub: Any = pub) -> None:
            probe.enter()
            pub.publish(msg)
            probe.published()
            probe.leave()

        node.create_subscription(cls, topic, cb, qos)
    return node


#: the nodes that are not estimators (they take --topic), by name
PEERS = {"echo": echo_node, "sink": sink_node}


def estimator_node(kind: str, params: dict[str, Any], probe: Probe, context: Any) -> Any:
    """The real node class of ``kind`` with callback/publish probes (its own code unchanged)."""
    from rclpy.parameter import Parameter

    from kf_estimator.nodes.ekf_node import EKFNode
    from kf_estimator.nodes.kalman_node import KalmanNode
    from kf_estimator.nodes.pf_node import PFNode
    from kf_estimator.nodes.ukf_node import UKFNode

    base = {"kalman": KalmanNode, "pf": PFNode, "ekf": EKFNode, "ukf": UKFNode}[kind]

    class Probed(base):  # type: ignore[misc, valid-type]
        def on_message(self, group: Any, msg: Any) -> None:
            probe.enter()
            super().on_message(group, msg)
            probe.leave()

        def publish_step(self, t: int, result: Any, forecast: Any) -> None:
            super().publish_step(t, result, forecast)
            probe.published()
            if probe.record:
                probe.steps.append([float(t), *map(float, result.y_pred), *map(float, result.innovation),
                                    *map(float, result.S.diagonal())])

    return Probed(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--node", required=True, choices=(*PEERS, "kalman", "pf", "ekf", "ukf"))
    ap.add_argument("--expect", type=int, required=True, help="messages to receive before stopping")
    ap.add_argument("--out", required=True)
    ap.add_argument("--topic", action="append", default=[], help="echo / sink: TOPIC:pkg/msg/Type")
    ap.add_argument("--param", action="append", default=[], help="NAME=VALUE (YAML)")
    ap.add_argument("--record", action="store_true")
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--ready", help="file to create once the node is subscribed")
    ap.add_argument("--executor", default=None, choices=("auto", "events", "single_threaded"),
                    help="executor of the node (default: KF_ESTIMATOR_EXECUTOR or auto)")
    ap.add_argument("--sim-time", action="store_true", help="echo / sink: run on /clock (use_sim_time)")
    ap.add_argument("--bag", default=None,
                    help="feed this bag in-process (kf_estimator.tools.replay.feed_bag) instead of waiting for DDS")
    args = ap.parse_args(argv)

    import rclpy
    from rclpy.context import Context

    from kf_estimator.nodes.executor import make_executor

    probe = Probe(args.record, args.expect)
    ctx = Context()
    rclpy.init(context=ctx)
    rss0 = rss_mb()
    if args.node in PEERS:
        node = PEERS[args.node]([tuple(t.rsplit(":", 1)) for t in args.topic], probe, ctx)
        if args.sim_time:   # the /clock subscription an estimator node with use_sim_time has too
            from rclpy.parameter import Parameter

            node.set_parameters([Parameter("use_sim_time", value=True)])
    else:
        params = {}
        for p in args.param:
            k, v = p.split("=", 1)
            params[k] = load_yaml_text(v, f"--param {k}")
        node = estimator_node(args.node, params, probe, ctx)
    timers = args.node not in PEERS and node.values["mode"] == "timer"
    ex, executor_kind = make_executor(ctx, args.executor, timers=timers)
    ex.add_node(node)
    rss_ready = rss_mb()
    peak_ready = peak_rss_mb()
    if args.ready:
        open(args.ready, "w").close()
    deadline = time.monotonic() + args.timeout
    idle = 0  # ns spent in spin_once calls that ran no subscription callback (waiting for data)
    clock = time.perf_counter_ns
    in_process = None
    if args.bag:   # the node fed in this process, as the replay command does
        from kf_estimator.tools.replay import feed_bag

        stats = feed_bag(node, args.bag, spin=lambda: ex.spin_once(timeout_sec=0.0))
        in_process = {"wall_s": stats.wall_s, "data_s": stats.data_s, "fed": stats.messages}
    while probe.n < args.expect and time.monotonic() < deadline and not args.bag:
        n0, t0 = probe.n, clock()
        ex.spin_once(timeout_sec=0.05)
        if probe.n == n0 and probe.first is not None:
            idle += clock() - t0
    timed_out = probe.n < args.expect
    if args.node not in PEERS:
        probe.t_in = None
        node.flush()
    cpu = time.process_time() - probe.cpu0   # all threads of the process (executor + DDS) since the first message
    summary = node.summary() if args.node not in PEERS else ""
    ns = max(probe.last_end - (probe.first or 0), 1)
    lat = np.sort(probe.latency[:probe.n_lat])

    def pct(q: float) -> float | None:
        return float(lat[min(len(lat) - 1, int(q * len(lat)))]) / 1e3 if len(lat) else None

    out = {
        "node": args.node, "executor": executor_kind, "received": probe.n, "expected": args.expect,
        "timed_out": timed_out,
        "span_s": ns / 1e9, "msgs_per_s": probe.n / (ns / 1e9), "busy_fraction": probe.busy / ns,
        "idle_fraction": idle / ns, "cpu_s": cpu, "msgs_per_cpu_s": probe.n / cpu if cpu > 0 else None,
        "latency_us": {"p50": pct(0.5), "p99": pct(0.99), "max": float(lat[-1]) / 1e3 if len(lat) else None,
                       "count": len(lat)},
        "rss_mb": {"start": rss0, "ready": rss_ready, "peak_at_ready": peak_ready, "samples": probe.rss,
                   "peak": peak_rss_mb()},
        "summary": summary, "steps": probe.steps if args.record else None, "in_process": in_process,
    }
    with open(args.out, "w") as fh:
        json.dump(out, fh)
    node.destroy_node()
    ex.shutdown(timeout_sec=1.0)
    rclpy.shutdown(context=ctx)
    return 1 if timed_out else 0


if __name__ == "__main__":
    sys.exit(main())
