"""Process lifecycle of an estimator node: start, spin until SIGINT/SIGTERM, drain, stop.

:func:`run_node` is every node's console-script main; :func:`start_node` and :func:`stop_node`
are its parts that the ``replay`` tool uses to run a node in its own process.
"""
from __future__ import annotations

import signal
import sys
import threading
import time
from typing import TYPE_CHECKING, Any, Sequence

import rclpy
from rclpy.duration import Duration
from rclpy.qos import ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ..errors import KfEstimatorError
from .errors import StartupError
from .executor import make_executor
from .help import help_text, wants_help
from .params_file import check_params_files
from .transport import fast_acknowledgements

if TYPE_CHECKING:
    from .base import EstimatorNode

#: heartbeat of the console scripts' reliable publishers (s)
NODE_HEARTBEAT_S = 0.05
#: their longest wait for the reliable subscribers' acknowledgements at exit (s)
EXIT_DELIVERY_S = 2.0


def start_node(cls: type[EstimatorNode], timers: bool | None = None,
               recording_types: dict[str, str] | None = None) -> tuple[EstimatorNode, Any, str]:
    """(node of ``cls`` on the default context, the executor spinning it, its kind) after rclpy.init.

    ``timers``: :func:`~kf_estimator.nodes.executor.make_executor`'s (None: the node's
    ``mode: timer``); ``recording_types``: the node's (see :class:`EstimatorNode`). Raises
    StartupError for a user's error (parameter, model file, channel, executor choice); any other
    exception is a bug and propagates."""
    try:
        node = cls() if recording_types is None else cls(recording_types=recording_types)
    except KfEstimatorError as exc:
        raise StartupError(str(exc)) from None
    try:
        executor, kind = make_executor(timers=node.values["mode"] == "timer" if timers is None else timers)
    except KfEstimatorError as exc:
        node.destroy_node()
        raise StartupError(str(exc)) from None
    executor.add_node(node)
    return node, executor, kind


def stop_node(node: EstimatorNode | None, executor: Any) -> None:
    """Shut down ``executor`` and destroy ``node`` (either may be None), then rclpy."""
    if executor is not None:
        executor.shutdown(timeout_sec=1.0)
    if node is not None:
        node.destroy_node()
    if rclpy.ok():
        rclpy.shutdown()


def wait_for_delivery(node: Any, timeout_s: float) -> bool:
    """Wait, at most ``timeout_s`` seconds in all, until every reliable subscriber acknowledged
    everything ``node``'s reliable publishers sent (nothing to wait for with best-effort QoS);
    True when all did. At exit, so that a recorder loses no step the node published."""
    deadline = time.monotonic() + timeout_s
    for pub in node.publishers:
        if pub.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
            continue
        left = deadline - time.monotonic()
        if left <= 0.0 or not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
            return False
    return True


def run_node(cls: type[EstimatorNode], argv: Sequence[str] | None = None) -> int:
    """Console-script main: start ROS, build the node, spin until SIGINT/SIGTERM; exit code.

    The executor is :func:`~kf_estimator.nodes.executor.make_executor`'s (``KF_ESTIMATOR_EXECUTOR``;
    by default rclpy's EventsExecutor in ``mode: data`` when this rclpy has one, else and in
    ``mode: timer`` the SingleThreadedExecutor).

    On SIGINT/SIGTERM the node processes its reorder buffer, publishes /diagnostics, waits up to
    EXIT_DELIVERY_S for its reliable subscribers' acknowledgements and prints its accounting.
    Start-up errors (bad parameter, params file, model file) print one line and return 2;
    ``-h`` / ``--help`` (before ``--ros-args``) prints the parameters and returns 0 without ROS.
    """
    args = list(sys.argv if argv is None else argv)
    prog = cls.NODE_NAME
    if wants_help(args):
        summary = (sys.modules[cls.__module__].__doc__ or cls.__doc__ or "").strip().split("\n\n")[0]
        print(help_text(prog, " ".join(summary.replace("``", "").split()), cls.parameter_specs()), end="")
        return 0
    problem = check_params_files(args, cls.parameter_specs())
    if problem:
        print(f"{prog}: error: {problem}", file=sys.stderr)
        return 2
    # reliable outputs: a sample the transport dropped is repaired within a heartbeat instead of
    # Fast DDS's default 3 s, so a recorder stopped right after the node still gets every step
    fast_acknowledgements(NODE_HEARTBEAT_S)
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rclpy reports a bad params file / ROS argument here, in its own classes
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"{prog}: error: cannot start ROS with these arguments: {first}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = executor = None
    try:
        try:
            node, executor, kind = start_node(cls)
        except StartupError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        node.get_logger().info(f"spinning with the {kind} executor")
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        node.flush()
        node.publish_diagnostics()
        for _ in range(5):
            executor.spin_once(timeout_sec=0.0)
        if not wait_for_delivery(node, EXIT_DELIVERY_S):
            node.get_logger().warning(f"reliable subscribers did not acknowledge every output within "
                                      f"{EXIT_DELIVERY_S:g} s of the stop")
        print(f"{prog}: {node.summary()}", file=sys.stderr, flush=True)
        node.finish()
        return 0
    finally:
        stop_node(node, executor)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
