"""The shared base of every estimator node: parameters, topics, time ordering, publishing.

A node is an :class:`EstimatorNode` subclass that says which estimator it builds and
declares that estimator's own parameters. Extension point (a complete node)::

    from kf_estimator.nodes.base import EstimatorNode, run_node
    from kf_estimator.nodes.params import ParamSpec

    class UKFNode(EstimatorNode):
        NODE_NAME = "ukf_node"              # default node name
        ESTIMATOR = "ukf"                   # kind passed to build_estimator
        PARAMETERS = (                      # the estimator's own parameters (validated)
            ParamSpec("alpha", "float", 1e-3, "sigma-point spread", minimum=0, strict=True),
        )

        def estimator_options(self, values):        # own parameter values -> factory options
            return {"alpha": values["alpha"]}

    def main(argv=None):
        return run_node(UKFNode, argv)

Override :meth:`EstimatorNode.load_model` (model file -> model) or
:meth:`EstimatorNode.build_estimator` (model -> Estimator) when the default
``build_estimator(ESTIMATOR, model, prediction_period, Q=, R=, x0=, P0=, **options)`` does
not fit (e.g. an ARMAX estimator built from the model's polynomial).

Common parameters (:data:`COMMON`): model_file, inputs, outputs, topic_types,
prediction_period, correction_every, horizon, reorder_window, sensor_timeout,
time_jump_threshold, flush_timeout, Q, R, x0, P0, qos, qos_depth, frame_id, mode,
diagnostics_period, mahalanobis_gate (plus ROS's use_sim_time).

Topics (``<name>`` = :attr:`kf_estimator.data.channels.Channel.name` of an output channel,
e.g. ``joint_states_velocity_0``), all published per grid step k with header stamp t_k:

    ~/predicted/<name>       measurement type   y(k|k-1) (the N-step one between corrections)
    ~/innovation/<name>      measurement type   y(k) - y(k|j), on corrected steps only
    ~/innovation_std/<name>  measurement type   sqrt(S_ii) of y(k|j) (for +-3 sigma bounds), every step
    ~/forecast/<name>        measurement type   y(k+horizon|k), stamp t_{k+horizon} (horizon > 0)
    ~/state                  std_msgs/Float64MultiArray   x(k|k) (n,), every step
    ~/nis                    std_msgs/Float64   NIS of the correction (corrected steps; same step
                                                as the ~/innovation messages published with it)
    /diagnostics             diagnostic_msgs/DiagnosticArray, every diagnostics_period seconds
    ~/reset                  std_srvs/Trigger service

Time (``mode: data``, the default): see :mod:`kf_estimator.nodes.scheduler`; a measurement is
used on the grid step nearest to its stamp; inputs are held from their step on; corrections
on steps where ``is_correction_step(k, correction_every)`` and a measurement fell on the step.
``mode: timer``: one step every prediction_period on the node clock (sim time with
use_sim_time), with the inputs last received and the measurements received since the last
correction. Unstamped messages (std_msgs/Float64) take the node clock's time on arrival.
"""
from __future__ import annotations

import array
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, ClassVar, NamedTuple, Sequence

import numpy as np

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy_impl
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger

from ..data.channels import Channel, ChannelError, parse_channel
from ..estimators.base import Estimator, StepResult
from ..estimators.factory import build_estimator
from ..estimators.guard import MahalanobisGate, NISGuard, guarded_step
from ..estimators.multirate import is_correction_step
from ..model.model_file import ModelFileError, load_model
from ..model.statespace import StateSpaceModel
from ..share import share_path
from ..tools.ros_env import fast_acknowledgements
from . import messages
from .diagnostics import Counters, NISWindow, RateMeter, StepTimer
from .executor import ExecutorChoiceError, make_executor
from .params import ParameterError, ParamSpec, declare, describe, matrix_param, unknown_names, validate_all
from .scheduler import INPUT, MEASUREMENT, InputHold, ReorderBuffer, SensorWatch, Step, Verdict, seconds_to_ns

RCLError = _rclpy_impl.RCLError   # what a refused publish raises
_monotonic, _perf_counter_ns = time.monotonic, time.perf_counter_ns   # looked up once (per message / step)
_BUFFERED = Verdict.BUFFERED   # an Enum member looked up on its class costs ~0.2 us (per message)
DEFAULT_MODEL = "config/models/robot_arm_demo.yaml"
DEFAULT_INPUTS = ["/robot_arm/motor_torque:wrench.torque.z"]
DEFAULT_OUTPUTS = ["/robot_arm/joint_states:velocity[0]"]

COMMON: tuple[ParamSpec, ...] = (
    ParamSpec("model_file", "string", DEFAULT_MODEL,
              "model file (kf_estimator/model/v1), absolute or relative to the package share folder"),
    ParamSpec("inputs", "string_list", DEFAULT_INPUTS, "input channels TOPIC:FIELD, one per model input"),
    ParamSpec("outputs", "string_list", DEFAULT_OUTPUTS, "measured output channels TOPIC:FIELD, one per model output"),
    ParamSpec("topic_types", "string_list", None, "explicit topic types TOPIC:pkg/msg/Type", optional=True),
    ParamSpec("prediction_period", "float", None, "prediction period in s (default: the model's Ts)",
              optional=True, minimum=0.0, strict=True),
    ParamSpec("correction_every", "int", 1, "correct on every N-th prediction step", minimum=1),
    ParamSpec("horizon", "int", 0, "steps of the extra forecast on ~/forecast (0: none)", minimum=0),
    ParamSpec("reorder_window", "float", 0.05, "reorder buffer length in s (data mode)", minimum=0.0),
    ParamSpec("sensor_timeout", "float", 0.5, "s without a measurement before a sensor counts as timed out",
              minimum=0.0, strict=True),
    ParamSpec("time_jump_threshold", "float", 1.0, "backward/forward stamp jump in s that resets the estimator",
              minimum=0.0, strict=True),
    ParamSpec("flush_timeout", "float", 0.5,
              "s of silence (steady clock) after which the reorder buffer is processed (0: never)", minimum=0.0),
    ParamSpec("Q", "float_list", None, "process noise covariance override (diagonal or row-major full)",
              optional=True),
    ParamSpec("R", "float_list", None, "measurement noise covariance override (diagonal or row-major full)",
              optional=True),
    ParamSpec("x0", "float_list", None, "initial state override (n numbers)", optional=True),
    ParamSpec("P0", "float_list", None, "initial covariance override (diagonal or row-major full)", optional=True),
    ParamSpec("qos", "string", "sensor_data", "subscription QoS", choices=("sensor_data", "reliable")),
    ParamSpec("qos_depth", "int", 100, "history depth of the subscriptions and publishers (0: keep all)",
              minimum=0),
    ParamSpec("frame_id", "string", "", "frame_id of published messages (empty: the measurement's)"),
    ParamSpec("mode", "string", "data", "scheduling mode", choices=("data", "timer")),
    ParamSpec("diagnostics_period", "float", 1.0, "s between /diagnostics messages", minimum=0.0, strict=True),
    ParamSpec("mahalanobis_gate", "float", 0.0,
              "skip a measured entry whose squared Mahalanobis distance e^2 / S exceeds this (chi-square, "
              "1 dof: 25 = 5 sigma, 5.7e-7 of good entries); 0: no gating", minimum=0.0),
)


class StartupError(RuntimeError):
    """The node cannot start; the message is one line a user can act on."""


STARTUP_ERRORS = (StartupError, ParameterError, ModelFileError, ChannelError, messages.MessageTypeError)


@dataclass
class TopicGroup:
    """One subscribed topic: its type and the input / output channels it carries (model indices)."""

    topic: str
    type_name: str
    cls: type
    inputs: list[tuple[int, Channel]] = field(default_factory=list)
    outputs: list[tuple[int, Channel]] = field(default_factory=list)
    stamped: bool = True
    frame_id: str = ""
    readers: dict[Channel, messages.ChannelReader] = field(default_factory=dict)
    decoder: messages.Decoder | None = None   # the subscription's CDR bytes -> message

    def __post_init__(self) -> None:
        self.joint_state = self.type_name == "sensor_msgs/msg/JointState"   # array lengths to check
        self._plan: tuple[list[tuple[int, messages.ChannelReader]], ...] | None = None   # read_all's readers

    def read_all(self, msg: Any) -> tuple[list[tuple[int, float]], list[tuple[int, float]]]:
        """(model index, value) of the input and of the output channels in ``msg``, the readers
        looked up once (the channel lists are fixed once the node has started; raises ChannelError)."""
        plan = self._plan
        if plan is None:
            plan = self._plan = (self._readers_of(self.inputs), self._readers_of(self.outputs))
        ins, outs = plan
        return ([(i, r.read(msg)) for i, r in ins] if ins else [],
                [(i, r.read(msg)) for i, r in outs] if outs else [])

    def _readers_of(self, channels: list[tuple[int, Channel]]) -> list[tuple[int, messages.ChannelReader]]:
        readers = self.readers
        for _, ch in channels:
            if ch not in readers:
                readers[ch] = messages.ChannelReader(ch)
        return [(i, readers[ch]) for i, ch in channels]


class Payload(NamedTuple):
    """What one accepted message contributes: (model index, value) for inputs and outputs."""

    group: TopicGroup
    inputs: list[tuple[int, float]]
    outputs: list[tuple[int, float]]


_new_payload = tuple.__new__   # Payload(...) without NamedTuple's Python-level __new__ (once per message)


class EstimatorNode(Node):
    """ROS 2 node running one :class:`~kf_estimator.estimators.base.Estimator` (module docstring)."""

    NODE_NAME: ClassVar[str] = "estimator_node"
    ESTIMATOR: ClassVar[str] = "kalman"
    PARAMETERS: ClassVar[tuple[ParamSpec, ...]] = ()
    DEFAULTS: ClassVar[dict[str, Any]] = {}   # this node's defaults of COMMON parameters (name -> value)

    # -- extension points --------------------------------------------------------------
    def estimator_options(self, values: dict[str, Any]) -> dict[str, Any]:
        """The factory options from this node's own (validated) PARAMETERS values."""
        return {}

    def load_model(self, path: str) -> StateSpaceModel:
        """Load the model file at ``path`` (raises ModelFileError)."""
        return load_model(path)

    def build_estimator(self, model: StateSpaceModel, period: float | None, options: dict[str, Any]) -> Estimator:
        """The estimator for ``model`` at ``period`` s (None: the model's Ts) with ``options``."""
        return build_estimator(self.ESTIMATOR, model, prediction_period=period, **options)

    @classmethod
    def common_specs(cls) -> tuple[ParamSpec, ...]:
        """:data:`COMMON` with this node's :attr:`DEFAULTS` applied."""
        unknown = set(cls.DEFAULTS) - {s.name for s in COMMON}
        if unknown:  # pragma: no cover - programming error
            raise ValueError(f"{cls.__name__}.DEFAULTS names no common parameter: {sorted(unknown)}")
        return tuple(replace(s, default=cls.DEFAULTS[s.name]) if s.name in cls.DEFAULTS else s for s in COMMON)

    # -- set-up --------------------------------------------------------------------------
    def __init__(self, *, context: Any = None, parameter_overrides: list | None = None,
                 node_name: str | None = None, namespace: str | None = None) -> None:
        super().__init__(node_name or self.NODE_NAME, context=context, namespace=namespace,
                         parameter_overrides=parameter_overrides)
        specs = self.common_specs() + tuple(self.PARAMETERS)
        raw = declare(self, specs)
        unknown = unknown_names(specs, self._parameter_overrides)
        if unknown:
            raise StartupError(
                f"unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(repr(u) for u in unknown)} "
                f"(known: {', '.join(s.name for s in specs)})")
        self.values = validate_all(specs, raw)
        v = self.values
        self._timer_mode = v["mode"] == "timer"
        if v["time_jump_threshold"] <= v["reorder_window"]:
            raise ParameterError("time_jump_threshold", f"a number > reorder_window ({v['reorder_window']:g})",
                                 v["time_jump_threshold"])
        self.model = self.load_model(self._model_path(v["model_file"]))
        self.input_channels = self._channels("inputs", v["inputs"], self.model.m, "inputs")
        self.output_channels = self._channels("outputs", v["outputs"], self.model.p, "outputs")
        self.estimator = self._make_estimator()
        self.period_ns = seconds_to_ns(self.estimator.Ts)
        self.every = int(v["correction_every"])
        self.horizon = int(v["horizon"])
        self.groups = self._groups(v["topic_types"] or [])

        self.counters = Counters()
        self.timer = StepTimer()
        self.rate = RateMeter()
        self.nis = NISWindow()
        self.hold = InputHold(self.model.m)
        self.buffer = ReorderBuffer(self.period_ns, seconds_to_ns(v["reorder_window"]),
                                    seconds_to_ns(v["time_jump_threshold"]), topics=list(self.groups))
        self.guard = NISGuard()
        self.gate = MahalanobisGate(v["mahalanobis_gate"]) if v["mahalanobis_gate"] > 0 else None
        self._reported: dict[str, int] = {}           # diagnostics key -> its total at the last report
        self.qos_events: dict[str, str] = {}          # topic -> last incompatible policy
        self.watch = SensorWatch([g.topic for g in self.groups.values() if g.outputs],
                                 seconds_to_ns(v["sensor_timeout"]))
        self.timed_out: list[str] = []
        self.last_step: int | None = None
        self.last_arrival = time.monotonic()
        self.arrival_of: dict[str, float] = {}        # topic -> steady-clock time of its last message
        self._timeline_start: float | None = None     # steady-clock time of the timeline's first message
        self._flush_timeout = float(v["flush_timeout"])
        self._oldest_ref = -math.inf                  # silent_topics' bound: oldest reference time it saw
        self._tick_k = 0
        self._tick_last: int | None = None
        self._pending_y = np.full(self.model.p, np.nan)
        self._p = self.model.p
        self._lock = threading.RLock()

        self._make_publishers()
        self.input_subscriptions = [self._subscribe(g) for g in self.groups.values()]
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_timer(v["diagnostics_period"], self.publish_diagnostics)
        if v["mode"] == "timer":
            self.create_timer(self.estimator.Ts, lambda: self._guarded("timer", self._on_tick))
        elif v["flush_timeout"] > 0:
            self._idle_interval = min(0.05, v["flush_timeout"] / 2)
            self._last_idle_check = time.monotonic()
            self.create_timer(self._idle_interval, lambda: self._guarded("flush", self._on_idle_check))
        self.get_logger().info(
            f"{self.ESTIMATOR} on model '{self.model.name}' (n={self.model.n}, m={self.model.m}, "
            f"p={self.model.p}), period {self.estimator.Ts:g} s, correction every {self.every}, "
            f"mode {v['mode']}; inputs {[c.text for c in self.input_channels]}, "
            f"outputs {[c.text for c in self.output_channels]}; messages read by "
            f"{ {g.topic: g.decoder.kind for g in self.groups.values()} }")

    def _model_path(self, name: str) -> str:
        """``model_file`` resolved: absolute as is, relative under the share folder, '' stays ''."""
        if not name or os.path.isabs(name):
            return name
        return os.fspath(share_path(*name.split("/")))

    def _channels(self, key: str, texts: Sequence[str], count: int, what: str) -> list[Channel]:
        if len(texts) != count:
            raise ParameterError(key, f"{count} channel{'s' if count != 1 else ''} (model '{self.model.name}' "
                                 f"has {count} {what}: {[s.name for s in getattr(self.model, what)]})", texts)
        out = []
        for i, text in enumerate(texts):
            try:
                out.append(parse_channel(text))
            except ChannelError as exc:
                raise StartupError(f"parameter '{key}[{i}]': {exc}") from None
        names = [c.name for c in out]
        if len(set(names)) != len(names):
            raise ParameterError(key, "channels with distinct short names (they name the ~/predicted/<name> "
                                 f"topics), short names {names}", texts)
        return out

    def _make_estimator(self) -> Estimator:
        v, model = self.values, self.model
        g = model.noise().G.shape[1] if (v["Q"] is not None) else model.n
        overrides = {
            "Q": matrix_param("Q", v["Q"], sorted({g, model.n})),
            "R": matrix_param("R", v["R"], [model.p]),
            "P0": matrix_param("P0", v["P0"], [model.n]),
            "x0": v["x0"],
        }
        options = {k: val for k, val in overrides.items() if val is not None}
        options.update(self.estimator_options(v))
        try:
            return self.build_estimator(model, v["prediction_period"], options)
        except ValueError as exc:
            text = str(exc).replace("option '", "parameter '", 1)
            raise StartupError(f"{self.ESTIMATOR} on model '{model.name}': {text}") from None

    def _groups(self, topic_types: Sequence[str]) -> dict[str, TopicGroup]:
        try:
            overrides = messages.parse_topic_types(topic_types)
            types = messages.resolve_types(self.input_channels + self.output_channels, overrides)
        except (messages.MessageTypeError, ChannelError) as exc:
            raise StartupError(f"parameter 'inputs'/'outputs': {exc}") from None
        groups: dict[str, TopicGroup] = {}
        for role, channels in (("inputs", self.input_channels), ("outputs", self.output_channels)):
            for i, ch in enumerate(channels):
                if ch.topic not in groups:
                    cls = messages.message_class(types[ch.topic])
                    groups[ch.topic] = TopicGroup(ch.topic, types[ch.topic], cls, stamped=messages.has_header(cls),
                                                  decoder=messages.Decoder(types[ch.topic], cls))
                getattr(groups[ch.topic], role).append((i, ch))
        return groups

    def _qos_out(self) -> QoSProfile:
        depth = self.values["qos_depth"]
        if depth == 0:
            return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

    def _qos_in(self) -> QoSProfile:
        """Subscriptions: ``sensor_data`` = best effort (rclpy's sensor-data profile) with a
        ``qos_depth`` history instead of 5, so a briefly busy node does not drop; or reliable."""
        qos = self._qos_out()
        if self.values["qos"] == "sensor_data":
            qos.reliability = qos_profile_sensor_data.reliability
            qos.durability = qos_profile_sensor_data.durability
        return qos

    def _make_publishers(self) -> None:
        qos = self._qos_out()
        self.pub_predicted, self.pub_innovation, self.pub_std, self.pub_forecast = [], [], [], []
        self._messages: dict[int, messages.ChannelMessage] = {}   # id(publisher) -> its reusable message
        self._outputs: list[Publisher] = []       # the step's publishers, whose subscribers are counted
        self.subscribers: dict[int, int] = {}     # id(publisher) -> matched subscriptions at this step
        self._listened = 0                        # publishers with a matched subscription at this step
        self._counters: list[tuple[int, Callable[[], int]]] = []   # (id(publisher), its count call)
        self._tap: Callable[[Publisher, Any, int], None] | None = None   # see tap_outputs
        self._step_t = 0                          # grid time (ns) of the step being published
        kinds = [(self.pub_predicted, "predicted"), (self.pub_innovation, "innovation"),
                 (self.pub_std, "innovation_std")] + ([(self.pub_forecast, "forecast")] if self.horizon > 0 else [])
        for ch in self.output_channels:
            cls = self.groups[ch.topic].cls
            for pubs, prefix in kinds:
                pubs.append(self._output_publisher(cls, f"~/{prefix}/{ch.name}", qos))
                self._messages[id(pubs[-1])] = messages.ChannelMessage(cls, ch)
        self.pub_state = self._output_publisher(Float64MultiArray, "~/state", qos)
        self.pub_nis = self._output_publisher(Float64, "~/nis", qos)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._state_msg = Float64MultiArray()
        self._state_msg.layout.dim = [MultiArrayDimension(label="x", size=self.model.n, stride=self.model.n)]
        self._nis_msg = Float64()

    def _output_publisher(self, cls: type, topic: str, qos: QoSProfile) -> Publisher:
        """A step publisher whose matched-subscription count :meth:`count_subscribers` reads each step."""
        pub = self.create_publisher(cls, topic, qos)
        self._outputs.append(pub)
        self._counters.append((id(pub), pub.handle.get_subscription_count))
        self.subscribers[id(pub)] = 0
        return pub

    def count_subscribers(self) -> None:
        """Read every output publisher's matched-subscription count into :attr:`subscribers`.

        The count is read on the rcl publisher itself (``Publisher.handle``), without the handle
        guard of ``Publisher.get_subscription_count`` (~1.1 us a call; 0.23 us without it): the
        publishers are the node's own and only its destroy_node, in the spinning thread, ends
        them. Read each step, the decision to publish stays the one of the subscriptions matched
        at that step (a cache fed by rclpy's publisher matched event would lag behind it: that
        event reaches the node only after the data the EventsExecutor has queued before it)."""
        counts, listened = self.subscribers, 0
        for key, count in self._counters:
            n = counts[key] = count()
            if n:
                listened += 1
        self._listened = listened

    def _subscribe(self, group: TopicGroup) -> Any:
        """A raw subscription (CDR bytes) whose callback decodes with the group's
        :class:`~kf_estimator.nodes.messages.Decoder` and hands the message to :meth:`on_message`."""
        events = SubscriptionEventCallbacks(
            incompatible_qos=lambda info, g=group: self._guarded(g.topic, self._on_incompatible_qos, g, info))
        return self.create_subscription(group.cls, group.topic,
                                        lambda raw, g=group: self._guarded(g.topic, self._on_raw, g, raw),
                                        self._qos_in(), event_callbacks=events, raw=True)

    def _on_raw(self, group: TopicGroup, raw: bytes) -> None:
        self.on_message(group, group.decoder(raw))

    def _on_incompatible_qos(self, group: TopicGroup, info: Any) -> None:
        """rclpy's requested-incompatible-QoS event: counted, logged, and shown on /diagnostics."""
        kind = getattr(info.last_policy_kind, "name", str(info.last_policy_kind))
        with self._lock:
            self.counters.incompatible_qos += 1
            self.qos_events[group.topic] = kind
        self.get_logger().warning(
            f"{group.topic}: a publisher offers incompatible QoS (last incompatible policy: {kind}); its messages "
            f"never reach this node (subscription qos '{self.values['qos']}'); counted in incompatible_qos")

    def _guarded(self, where: str, fn: Any, *args: Any) -> None:
        """Run a callback; an unexpected exception is counted and logged (throttled), never fatal."""
        try:
            fn(*args)
        except Exception as exc:
            self.counters.callback_errors += 1
            self.get_logger().error(f"{where}: unexpected error (counted in callback_errors): {exc!r}",
                                    throttle_duration_sec=5.0)

    # -- message intake --------------------------------------------------------------------
    def _warn(self, text: str) -> None:
        self.get_logger().warning(text, throttle_duration_sec=5.0)

    def on_message(self, group: TopicGroup, msg: Any) -> None:
        """Subscription callback: read, check, and buffer (data mode) or hold (timer mode)."""
        with self._lock:
            counters = self.counters
            counters.received += 1
            now = self.last_arrival = _monotonic()
            self.arrival_of[group.topic] = now
            if self._timeline_start is None:
                self._timeline_start = now
            if group.joint_state:
                bad = messages.length_mismatch(msg)
                if bad:
                    counters.reject("bad_length")
                    self._warn(f"{group.topic}: message rejected: {bad}")
                    return
            try:
                ins, outs = group.read_all(msg)
            except ChannelError as exc:
                counters.reject("missing_field")
                self._warn(f"{group.topic}: message rejected: {exc}")
                return
            isfinite = math.isfinite
            n_bad = 0
            for _, x in ins:
                if not isfinite(x):
                    n_bad += 1
            for _, x in outs:
                if not isfinite(x):
                    n_bad += 1
            if n_bad:   # the rare path: drop the non-finite values (all of them: reject the message)
                if n_bad == len(ins) + len(outs):
                    counters.reject("non_finite")
                    self._warn(f"{group.topic}: message rejected: no finite value in {[x for _, x in ins + outs]}")
                    return
                counters.non_finite_values += n_bad
                ins = [(i, x) for i, x in ins if isfinite(x)]
                outs = [(i, x) for i, x in outs if isfinite(x)]
            if group.stamped:   # the type has a header (has_header at start-up)
                t = msg.header.stamp
                stamp = t.sec * 1_000_000_000 + t.nanosec
            else:
                stamp = self.get_clock().now().nanoseconds
            if stamp is None or stamp <= 0:
                counters.reject("bad_stamp")
                self._warn(f"{group.topic}: message rejected: header stamp {stamp} ns is not set")
                return
            if group.stamped and not group.frame_id:
                group.frame_id = msg.header.frame_id
            payload = _new_payload(Payload, (group, ins, outs))
            if self._timer_mode:
                self._hold_now(payload)
            else:
                self._buffer(stamp, payload)

    def _buffer(self, stamp: int, payload: Payload) -> None:
        rank = INPUT if payload.inputs else MEASUREMENT
        topic = payload.group.topic
        verdict = self.buffer.push(stamp, rank, payload, topic)
        if verdict is _BUFFERED:   # the common path
            steps = self.buffer.release(silent=self.silent_topics(self.last_arrival))
            if steps:
                self._run(steps)
            return
        if verdict is Verdict.JUMP_BACK or verdict is Verdict.JUMP_FORWARD:
            newest = self.buffer.newest
            self.get_logger().warning(
                f"time jump {'backward' if verdict is Verdict.JUMP_BACK else 'forward'}: "
                f"{payload.group.topic} stamp {stamp * 1e-9:.6f} s after {newest * 1e-9:.6f} s; "
                "resetting the estimator")
            self.counters.time_jumps += 1
            self.restart(straggling=verdict is Verdict.JUMP_BACK)
            self._timeline_start = self.last_arrival
            verdict = self.buffer.push(stamp, rank, payload, topic)
        if verdict is Verdict.LATE:
            self.counters.late += 1
            done = self.buffer.last_time
            self._warn(f"{topic}: late message (stamp {stamp * 1e-9:.6f} s, " + (
                f"already processed up to {done * 1e-9:.6f} s); increase reorder_window" if done is not None else
                "from before the last backward time jump)"))
            return
        self._run(self.buffer.release(silent=self.silent_topics(self.last_arrival)))

    def silent_topics(self, now: float) -> list[str]:
        """Topics without a message for flush_timeout s of steady-clock time (since the timeline
        started, for a topic that has not delivered): they do not hold the release back.

        The oldest reference time of the last look bounds them all (arrivals and timeline starts
        only grow), so while ``now`` is within flush_timeout of it no topic is looked at."""
        timeout = self._flush_timeout
        start = self._timeline_start
        if timeout <= 0 or start is None or now - self._oldest_ref < timeout:
            return []
        arrival = self.arrival_of
        out = []
        oldest = math.inf
        for t in self.groups:
            last = arrival.get(t, 0.0)
            ref = last if last > start else start
            if now - ref >= timeout:
                out.append(t)
            if ref < oldest:
                oldest = ref
        self._oldest_ref = oldest
        return out

    def _on_idle_check(self) -> None:
        """Flush the reorder buffer after ``flush_timeout`` s without a message. A check that runs
        late (the executor itself was stalled) only re-arms: queued messages go first."""
        now = time.monotonic()
        stalled = now - self._last_idle_check > 2 * self._idle_interval
        self._last_idle_check = now
        with self._lock:
            if stalled or not len(self.buffer):
                return
            if now - self.last_arrival >= self.values["flush_timeout"]:
                self._run(self.buffer.release(flush=True))
            else:
                silent = self.silent_topics(now)
                if silent:
                    self._run(self.buffer.release(silent=silent))

    def flush(self) -> None:
        """Process everything in the reorder buffer now (data mode)."""
        with self._lock:
            self._run(self.buffer.release(flush=True))

    def restart(self, straggling: bool = False) -> None:
        """Flush, then reset the estimator, the input hold, the sensor watch and the grid (counted);
        ``straggling``: after a backward time jump (see :meth:`ReorderBuffer.restart`)."""
        with self._lock:
            self._run(self.buffer.release(flush=True))
            self.buffer.restart(straggling=straggling)
            self._timeline_start = None
            self.guard.clear()
            if self.gate is not None:
                self.gate.clear()
            self.estimator.reset()
            self.hold.reset()
            self.watch.reset()
            self.nis.clear()
            self.last_step = None
            self._tick_k, self._tick_last = 0, None
            self._pending_y[:] = np.nan
            self.counters.resets += 1

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.restart()
        response.success = True
        response.message = f"estimator reset ({self.counters.resets} resets so far)"
        return response

    # -- stepping --------------------------------------------------------------------------
    def _run(self, steps: list[Step]) -> None:
        counters, update, seen, every, p = self.counters, self.hold.update, self.watch.seen, self.every, self._p
        isnan, nan = math.isnan, math.nan
        for step in steps:
            y = [nan] * p   # floats, not numpy scalars; an array only for a correction
            measured = False
            items = step.items
            for item in items:
                payload: Payload = item.payload
                for i, x in payload.inputs:
                    update(i, x)
                outputs = payload.outputs
                if outputs:
                    for i, x in outputs:
                        if not isnan(y[i]):
                            counters.superseded += 1
                        y[i] = x
                    measured = True
                    seen(payload.group.topic, step.t)
            counters.processed += len(items)
            due = is_correction_step(step.k, every)
            if measured and not due:
                counters.unused_measurements += 1
            self.advance(step.k, step.t, np.array(y) if (measured and due) else None)

    def _hold_now(self, payload: Payload) -> None:
        for i, x in payload.inputs:
            self.hold.update(i, x)
        for i, x in payload.outputs:
            if not math.isnan(self._pending_y[i]):
                self.counters.superseded += 1
            self._pending_y[i] = x
        if payload.outputs:
            self.watch.seen(payload.group.topic, self.get_clock().now().nanoseconds)
        self.counters.processed += 1

    def _on_tick(self) -> None:
        with self._lock:
            now = self.get_clock().now().nanoseconds
            if self._tick_last is not None and abs(now - self._tick_last) > self.buffer.jump:
                self.get_logger().warning(f"clock jump from {self._tick_last * 1e-9:.6f} s to {now * 1e-9:.6f} s; "
                                          "resetting the estimator")
                self.counters.time_jumps += 1
                self.restart()
            self._tick_last = now
            k = self._tick_k
            self._tick_k += 1
            y = None
            if is_correction_step(k, self.every) and np.isfinite(self._pending_y).any():
                y = self._pending_y.copy()
                self._pending_y[:] = np.nan
            self.advance(k, now, y)

    def advance(self, k: int, t: int, y: np.ndarray | None) -> StepResult:
        """One estimator step k at grid time ``t`` ns with the held inputs and ``y`` (p,) or None; publishes."""
        u = np.array(self.hold.values, dtype=float)
        t0 = _perf_counter_ns()
        result = guarded_step(self.estimator, self.guard, u, y, self.gate)
        forecast = self.estimator.forecast(u, self.horizon)[-1] if self.horizon > 0 else None
        self.timer.add(_perf_counter_ns() - t0)
        self.rate.tick()
        counters = self.counters
        counters.steps += 1
        self.last_step = k
        self.timed_out = self.watch.timed_out(t)
        if result.corrected:
            counters.corrections += 1
            self.nis.add(result.nis, result.n_measured)
        self.publish_step(t, result, forecast)
        return result

    def publish_step(self, t: int, result: StepResult, forecast: np.ndarray | None) -> None:
        """Publish the messages of one step (module docstring). A publisher without a matched
        subscriber (:attr:`subscribers`) is skipped (its output QoS is volatile: a later
        subscriber gets only the messages published after it matched either way); the counters
        are updated by the caller."""
        self.count_subscribers()
        tap = self._tap
        if not self._listened and tap is None:
            return
        self._step_t = t
        counts, S = self.subscribers, result.S
        for j, ch in enumerate(self.output_channels):
            frame = self.values["frame_id"] or self.groups[ch.topic].frame_id
            self._send(self.pub_predicted[j], result.y_pred[j], t, frame)
            self._send(self.pub_std[j], math.sqrt(max(S[j, j], 0.0)), t, frame)   # NaN stays NaN
            if result.corrected and math.isfinite(result.innovation[j]):
                self._send(self.pub_innovation[j], result.innovation[j], t, frame)
            if forecast is not None:
                self._send(self.pub_forecast[j], forecast[j], t + self.horizon * self.period_ns, frame)
        if counts[id(self.pub_state)] or tap is not None:
            self._state_msg.data = array.array("d", result.x)
            self._publish(self.pub_state, self._state_msg)
        if result.corrected and (counts[id(self.pub_nis)] or tap is not None):
            self._nis_msg.data = float(result.nis)
            self._publish(self.pub_nis, self._nis_msg)

    def _send(self, pub: Publisher, value: float, t_ns: int, frame_id: str) -> None:
        """Publish ``value`` at ``t_ns`` in ``pub``'s reusable channel message, if anyone subscribes."""
        if self.subscribers[id(pub)] or self._tap is not None:
            self._publish(pub, self._messages[id(pub)].fill(value, t_ns, frame_id))

    def tap_outputs(self, tap: Callable[[Publisher, Any, int], None] | None) -> None:
        """Also hand every message of a step to ``tap(publisher, message, step time ns)`` (None:
        stop), whether or not the publisher has subscribers (it publishes only to those it has).
        The message object is reused by the next step: serialise or copy it in the tap. Used by
        the ``replay`` command to write the outputs to a bag in the node's process."""
        self._tap = tap

    def _publish(self, pub: Publisher, msg: Any) -> None:
        """``pub.publish(msg)``; a message the middleware refuses (a reliable keep-all history full
        behind a subscriber that does not keep up) is counted in ``publish_errors`` and logged at
        most every 5 s: the step goes on. A tap (:meth:`tap_outputs`) gets it first."""
        tap = self._tap
        if tap is not None:
            tap(pub, msg, self._step_t)
            if not self.subscribers[id(pub)]:
                return
        try:
            pub.publish(msg)
        except RCLError as exc:
            self.counters.publish_errors += 1
            self.get_logger().warning(f"{pub.topic_name}: message not published ({str(exc).splitlines()[0]}); "
                                      f"{self.counters.publish_errors} in all", throttle_duration_sec=5.0)

    # -- diagnostics ---------------------------------------------------------------------------
    def diagnostic_values(self) -> dict[str, str]:
        """The key/values of the /diagnostics status (also used by tests and the exit summary)."""
        c = self.counters
        mean_us, max_us = self.timer.summary()
        nis_mean, low, high, m = self.nis.summary()
        health = self.estimator.health
        out = {
            "received": c.received, "processed": c.processed, "late": c.late,
            "rejected": c.rejected_total, **{f"rejected_{k}": n for k, n in c.rejected.items()},
            "buffered": len(self.buffer), "non_finite_values": c.non_finite_values,
            "non_finite_measurements": health.nonfinite_measurements, "non_finite_inputs": health.nonfinite_inputs,
            "superseded": c.superseded, "unused_measurements": c.unused_measurements,
            "time_jumps": c.time_jumps, "resets": c.resets + health.resets, "steps": c.steps,
            "callback_errors": c.callback_errors, "publish_errors": c.publish_errors,
            "divergence_resets": health.extra.get("nis_resets", 0), "incompatible_qos": c.incompatible_qos,
            "gated": health.gated, "gate_resets": health.extra.get("gate_resets", 0),
            "corrections": c.corrections, "achieved_rate_hz": f"{self.rate.rate():.3f}",
            "prediction_rate_hz": f"{1e9 / self.period_ns:.3f}",
            "compute_time_mean_us": f"{mean_us:.1f}", "compute_time_max_us": f"{max_us:.1f}",
            "nis_mean": f"{nis_mean:.4g}", "nis_band_low": f"{low:.4g}", "nis_band_high": f"{high:.4g}",
            "nis_window": m, "sensor_timeout": ",".join(self.timed_out) or "none",
        }
        return {k: str(val) for k, val in out.items()}

    def publish_diagnostics(self) -> None:
        """Publish one DiagnosticArray on /diagnostics."""
        with self._lock:
            values = self.diagnostic_values()
            nis_mean, low, high, m = self.nis.summary()
        problems = self.type_mismatches()
        for topic, kind in sorted(self.qos_events.items()):
            problems.append(f"incompatible QoS on {topic} (policy {kind}): a publisher's messages never arrive")
        if n := self._since_report("divergence_resets", values):
            problems.append(f"divergence: the NIS guard reset the filter {n} time(s) since the last report "
                            f"({values['divergence_resets']} in all)")
        if n := self._since_report("publish_errors", values):
            problems.append(f"{n} output message(s) refused by the middleware since the last report "
                            f"(a subscriber not keeping up with a reliable keep-all history)")
        if n := self._since_report("gate_resets", values):
            problems.append(f"lost: the Mahalanobis gate rejected every measurement for "
                            f"{self.gate.max_consecutive if self.gate else 0} corrections in a row; filter reset "
                            f"{n} time(s) since the last report")
        if self.timed_out:
            problems.append(f"sensor timeout: {', '.join(self.timed_out)} (predicting only)")
        if m >= 20 and not (low <= nis_mean <= high):
            problems.append(f"NIS mean {nis_mean:.3g} outside the {100 * (1 - self.nis.alpha):g}% chi-square band "
                            f"[{low:.3g}, {high:.3g}]")
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if problems else DiagnosticStatus.OK,
            name=f"{self.get_fully_qualified_name()}: estimator",
            message="; ".join(problems) or "ok",
            hardware_id=self.model.name,
            values=[KeyValue(key=k, value=val) for k, val in values.items()],
        )
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(array)

    def _since_report(self, key: str, values: dict[str, str]) -> int:
        """How much the count ``values[key]`` grew since the last call for ``key`` (which it records)."""
        total = int(values[key])
        grown = total - self._reported.get(key, 0)
        self._reported[key] = total
        return max(grown, 0)

    def type_mismatches(self) -> list[str]:
        """Subscribed topics that someone publishes with another type (they never reach the node)."""
        out = []
        for group in self.groups.values():
            others = sorted({i.topic_type for i in self.get_publishers_info_by_topic(group.topic)} - {group.type_name})
            if others:
                out.append(f"{group.topic} is published as {', '.join(others)}, expected {group.type_name}")
        return out

    def wait_for_delivery(self, timeout_s: float) -> bool:
        """Wait, at most ``timeout_s`` seconds in all, until every reliable subscriber acknowledged
        everything this node's reliable publishers sent (nothing to wait for with best-effort
        QoS); True when all did. At exit, so that a recorder loses no step the node published."""
        deadline = time.monotonic() + timeout_s
        for pub in self.publishers:
            if pub.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                continue
            left = deadline - time.monotonic()
            if left <= 0.0 or not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                return False
        return True

    def summary(self) -> str:
        """One line of message accounting for the log at exit."""
        v = self.diagnostic_values()
        keys = ("received", "processed", "late", "rejected", "rejected_non_finite", "rejected_missing_field",
                "rejected_bad_stamp", "rejected_bad_length", "buffered", "steps", "corrections", "time_jumps", "resets")
        return " ".join(f"{k}={v[k]}" for k in keys)


def params_files(args: Sequence[str]) -> list[str]:
    """The ``--params-file FILE`` paths among the ROS arguments of ``args``."""
    out, ros = [], False
    for i, arg in enumerate(args):
        if arg == "--ros-args":
            ros = True
        elif arg == "--":
            ros = False
        elif ros and arg == "--params-file" and i + 1 < len(args):
            out.append(args[i + 1])
    return out


def check_params_files(args: Sequence[str], specs: Sequence[ParamSpec]) -> str | None:
    """One line naming the first parameter of a ``--params-file`` that rcl's YAML parser would
    refuse without naming it (a list mixing types) or silently drop (an empty list); None when fine.

    Only what rcl cannot report by name is checked here; types and shapes are validated after
    rclpy.init by :func:`~kf_estimator.nodes.params.validate_all`.
    """
    import yaml

    known = {s.name: s for s in specs}
    for path in params_files(args):
        try:
            with open(path, encoding="utf-8") as f:
                doc = yaml.safe_load(f)
        except OSError:
            continue  # rcl reports a missing / unreadable file itself
        except yaml.YAMLError:
            continue  # rcl reports a YAML syntax error itself, with its line
        for name, value in _ros_parameters(doc):
            if isinstance(value, list) and not value:
                spec = known.get(name)
                expected = spec.expected() if spec is not None else "a non-empty list"
                return (f"params file {path}: parameter '{name}': expected {expected}, found an empty list "
                        "(rcl drops it, so the parameter would silently keep its default: give values or "
                        "remove the line)")
            if isinstance(value, list) and len({_yaml_kind(x) for x in value}) > 1:
                spec = known.get(name)
                expected = spec.expected() if spec is not None else "a list of one type"
                hint = ("; rcl needs every number written the same way, e.g. 1.0 instead of 1"
                        if {_yaml_kind(x) for x in value} == {"integer", "double"} else "")
                return (f"params file {path}: parameter '{name}': expected {expected} (all elements of one "
                        f"type), found {describe(value)}{hint}")
    return None


def _yaml_kind(x: Any) -> str:
    """The rcl parameter type of one YAML list element."""
    if isinstance(x, bool):
        return "bool"
    if isinstance(x, int):
        return "integer"
    if isinstance(x, float):
        return "double"
    return type(x).__name__


def _ros_parameters(doc: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """(name, value) of every parameter under any ``ros__parameters`` key of a params file."""
    out: list[tuple[str, Any]] = []
    if not isinstance(doc, dict):
        return out
    for key, val in doc.items():
        if key == "ros__parameters" and isinstance(val, dict):
            out += _flatten(val)
        elif isinstance(val, dict):
            out += _ros_parameters(val)
    return out


def _flatten(params: dict, prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for key, val in params.items():
        name = f"{prefix}{key}"
        out += _flatten(val, name + ".") if isinstance(val, dict) else [(name, val)]
    return out


class NodeStartError(RuntimeError):
    """The node or its executor could not be built (the message is the one line to print)."""


def start_node(cls: type[EstimatorNode], timers: bool | None = None) -> tuple[EstimatorNode, Any, str]:
    """(node of ``cls`` on the default context, the executor spinning it, its kind) after
    rclpy.init; ``timers``: :func:`make_executor`'s (None: the node's ``mode: timer``). Raises
    NodeStartError for a start-up error (parameter, params file, model file, executor choice)."""
    try:
        node = cls()
    except STARTUP_ERRORS as exc:
        raise NodeStartError(str(exc)) from None
    try:
        executor, kind = make_executor(timers=node.values["mode"] == "timer" if timers is None else timers)
    except ExecutorChoiceError as exc:
        node.destroy_node()
        raise NodeStartError(str(exc)) from None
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


#: heartbeat of the console scripts' reliable publishers (s)
NODE_HEARTBEAT_S = 0.05
#: their longest wait for the reliable subscribers' acknowledgements at exit (s)
EXIT_DELIVERY_S = 2.0


def run_node(cls: type[EstimatorNode], argv: Sequence[str] | None = None) -> int:
    """Console-script main: start ROS, build the node, spin until SIGINT/SIGTERM; exit code.

    The executor is :func:`~kf_estimator.nodes.executor.make_executor`'s (``KF_ESTIMATOR_EXECUTOR``;
    by default rclpy's EventsExecutor in ``mode: data`` when this rclpy has one, else and in
    ``mode: timer`` the SingleThreadedExecutor).

    On SIGINT/SIGTERM the node processes its reorder buffer, publishes /diagnostics, waits up to
    EXIT_DELIVERY_S for its reliable subscribers' acknowledgements and prints its accounting.
    Start-up errors (bad parameter, params file, model file) print one line and return 2.
    """
    args = list(sys.argv if argv is None else argv)
    prog = cls.NODE_NAME
    problem = check_params_files(args, cls.common_specs() + tuple(cls.PARAMETERS))
    if problem:
        print(f"{prog}: error: {problem}", file=sys.stderr)
        return 2
    # reliable outputs: a sample the transport dropped is repaired within a heartbeat (with Fast
    # DDS's default 3 s a recorder once missed 1,061 of 2,000 predictions of a node stopped 0.5 s
    # after a burst)
    fast_acknowledgements(NODE_HEARTBEAT_S)
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rclpy reports a bad params file / ROS argument here
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"{prog}: error: cannot start ROS with these arguments: {first}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = executor = None
    try:
        try:
            node, executor, kind = start_node(cls)
        except NodeStartError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        node.get_logger().info(f"spinning with the {kind} executor")
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        node.flush()
        node.publish_diagnostics()
        for _ in range(5):
            executor.spin_once(timeout_sec=0.0)
        if not node.wait_for_delivery(EXIT_DELIVERY_S):
            node.get_logger().warning(f"reliable subscribers did not acknowledge every output within "
                                      f"{EXIT_DELIVERY_S:g} s of the stop")
        print(f"{prog}: {node.summary()}", file=sys.stderr, flush=True)
        return 0
    finally:
        stop_node(node, executor)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
