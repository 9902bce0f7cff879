"""The publishers of an estimator node's step outputs and of its /diagnostics.

Per grid step k (stamp t_k), for every output channel ``<name>`` (in the measurement's type):
``~/predicted/<name>``, ``~/innovation/<name>`` (corrected steps), ``~/innovation_std/<name>``,
``~/forecast/<name>`` (``horizon`` > 0, stamp t_{k+horizon}); then ``~/state`` and ``~/nis``
(corrected steps). A publisher without a matched subscriber is skipped: its QoS is volatile,
so a later subscriber gets only the messages published after it matched either way.
"""
from __future__ import annotations

import array
import copy
import math
from typing import Any, Callable, Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy_impl
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

from ..data.channels import Channel
from ..estimators.base import StepResult
from . import messages
from .diagnostics import Counters
from .intake import TopicGroup
from .transport import qos_overrides

RCLError = _rclpy_impl.RCLError   # what a refused publish raises

Tap = Callable[[Publisher, Any, int], None]


class StepOutputs:
    """The step publishers of ``node`` and their reusable messages (module docstring).

    Parameters
    ----------
    node
        The rclpy node that owns the publishers.
    channels
        The output channels (model order).
    groups
        The topic group of each output channel (its message class and learned frame_id).
    n
        State dimension (the length of ``~/state``).
    horizon
        Steps of the ``~/forecast`` prediction (0: no forecast publishers).
    period_ns
        Prediction period (ns): the forecast's stamp is ``horizon * period_ns`` after the step's.
    frame_id
        frame_id of every message (empty: the measurement's, learned by its topic group).
    qos
        The publishers' QoS.
    counters
        Where refused messages are counted (``publish_errors``).
    """

    def __init__(self, node: Any, channels: Sequence[Channel], groups: Sequence[TopicGroup], n: int,
                 horizon: int, period_ns: int, frame_id: str, qos: QoSProfile, counters: Counters) -> None:
        self._node = node
        self._counters_of = counters
        self.channels = list(channels)
        self.groups = list(groups)
        self.horizon = int(horizon)
        self._period_ns = int(period_ns)
        self._forecast_dt = self.horizon * self._period_ns
        self.frame_id = frame_id
        count = len(self.channels)
        # per output channel; None while its topic's type is not known (see :meth:`retype`)
        self.predicted: list[Publisher | None] = [None] * count
        self.innovation: list[Publisher | None] = [None] * count
        self.innovation_std: list[Publisher | None] = [None] * count
        self.forecast: list[Publisher | None] = [None] * count if self.horizon > 0 else []
        self._messages: dict[int, messages.ChannelMessage] = {}   # id(publisher) -> its reusable message
        self.step_publishers: list[Publisher] = []   # whose matched subscriptions are counted every step
        self.subscribers: dict[int, int] = {}        # id(publisher) -> matched subscriptions at this step
        self._listened = 0                           # publishers with a matched subscription at this step
        self._counts: list[tuple[int, Callable[[], int]]] = []   # (id(publisher), its count call)
        self._tap: Tap | None = None
        self._step_t = 0                             # grid time (ns) of the step being published
        self._qos = qos
        self._kinds = [(self.predicted, "predicted"), (self.innovation, "innovation"),
                       (self.innovation_std, "innovation_std")] + ([(self.forecast, "forecast")] if self.horizon > 0
                                                                    else [])
        for group in {id(g): g for g in self.groups}.values():
            if group.typed:
                self.retype(group)
        self.state = self._step_publisher(Float64MultiArray, "~/state", qos)
        self.nis = self._step_publisher(Float64, "~/nis", qos)
        self._state_msg = Float64MultiArray()
        self._state_msg.layout.dim = [MultiArrayDimension(label="x", size=n, stride=n)]
        self._nis_msg = Float64()

    def retype(self, group: TopicGroup) -> None:
        """(Re)create the step publishers of ``group``'s output channels in its (new) type."""
        for j, (ch, g) in enumerate(zip(self.channels, self.groups)):
            if g is not group:
                continue
            for pubs, prefix in self._kinds:
                old = pubs[j]
                if old is not None:
                    self._drop(old)
                pubs[j] = self._step_publisher(group.cls, f"~/{prefix}/{ch.name}", self._qos)
                self._messages[id(pubs[j])] = messages.ChannelMessage(group.cls, ch)

    def _drop(self, pub: Publisher) -> None:
        """Forget and destroy one step publisher."""
        key = id(pub)
        self.step_publishers.remove(pub)
        self._counts = [(k, c) for k, c in self._counts if k != key]
        self.subscribers.pop(key, None)
        self._messages.pop(key, None)
        self._node.destroy_publisher(pub)

    def _step_publisher(self, cls: type, topic: str, qos: QoSProfile) -> Publisher:
        """A publisher whose matched-subscription count :meth:`count_subscribers` reads each step."""
        # a copy: rclpy writes the topic's qos_overrides.* parameters into the profile it is given
        pub = self._node.create_publisher(cls, topic, copy.copy(qos), qos_overriding_options=qos_overrides())
        self.step_publishers.append(pub)
        self._counts.append((id(pub), pub.handle.get_subscription_count))
        self.subscribers[id(pub)] = 0
        return pub

    def retune(self, n: int, horizon: int, frame_id: str) -> None:
        """A running node's new state size ``n`` (a model swap), ``horizon`` (> 0 only when it
        was > 0 at start: the forecast publishers exist then) and ``frame_id``."""
        if (horizon > 0) != (self.horizon > 0):  # pragma: no cover - the node refuses such a change
            raise ValueError(f"horizon {self.horizon} -> {horizon}: forecast publishers cannot appear or go")
        self.horizon = int(horizon)
        self._forecast_dt = self.horizon * self._period_ns
        self.frame_id = frame_id
        self._state_msg.layout.dim[0].size = self._state_msg.layout.dim[0].stride = int(n)

    def count_subscribers(self) -> None:
        """Read every step publisher's matched-subscription count into :attr:`subscribers`.

        The count is read on the rcl publisher itself (``Publisher.handle``), without the handle
        guard of ``Publisher.get_subscription_count``, which costs several times the read: the
        publishers are the node's own and only its destroy_node, in the spinning thread, ends
        them. Read each step, the decision to publish stays the one of the subscriptions matched
        at that step (a cache fed by rclpy's publisher matched event would lag behind it: that
        event reaches the node only after the data the EventsExecutor has queued before it)."""
        counts, listened = self.subscribers, 0
        for key, count in self._counts:
            n = counts[key] = count()
            if n:
                listened += 1
        self._listened = listened

    def tap(self, tap: Tap | None) -> None:
        """Also hand every message of a step to ``tap(publisher, message, step time ns)`` (None:
        stop), whether or not the publisher has subscribers (it publishes only to those it has).
        The message object is reused by the next step: serialise or copy it in the tap."""
        self._tap = tap

    def publish_step(self, t: int, result: StepResult, forecast: np.ndarray | None) -> None:
        """Publish the messages of one step at grid time ``t`` ns (its stamp) from the estimator's
        ``result``, with the forecast y(k+horizon|k) (p,) or None."""
        self.count_subscribers()
        tap = self._tap
        if not self._listened and tap is None:
            return
        self._step_t = t
        counts, S, fixed, groups = self.subscribers, result.S, self.frame_id, self.groups
        for j in range(len(groups)):
            if self.predicted[j] is None:   # the topic's type is not known yet
                continue
            frame = fixed or groups[j].frame_id
            self._send(self.predicted[j], result.y_pred[j], t, frame)
            self._send(self.innovation_std[j], math.sqrt(max(S[j, j], 0.0)), t, frame)   # NaN stays NaN
            if result.corrected and math.isfinite(result.innovation[j]):
                self._send(self.innovation[j], result.innovation[j], t, frame)
            if forecast is not None:
                self._send(self.forecast[j], forecast[j], t + self._forecast_dt, frame)
        if counts[id(self.state)] or tap is not None:
            self._state_msg.data = array.array("d", result.x)
            self._publish(self.state, self._state_msg)
        if result.corrected and (counts[id(self.nis)] or tap is not None):
            self._nis_msg.data = float(result.nis)
            self._publish(self.nis, self._nis_msg)

    def _send(self, pub: Publisher, value: float, t_ns: int, frame_id: str) -> None:
        """Publish ``value`` at ``t_ns`` in ``pub``'s reusable channel message, if anyone subscribes."""
        if self.subscribers[id(pub)] or self._tap is not None:
            self._publish(pub, self._messages[id(pub)].fill(value, t_ns, frame_id))

    def _publish(self, pub: Publisher, msg: Any) -> None:
        """``pub.publish(msg)``; a message the middleware refuses (a reliable keep-all history full
        behind a subscriber that does not keep up) is counted in ``publish_errors`` and logged at
        most every 5 s: the step goes on. A tap (:meth:`tap`) gets it first."""
        tap = self._tap
        if tap is not None:
            tap(pub, msg, self._step_t)
            if not self.subscribers[id(pub)]:
                return
        try:
            pub.publish(msg)
        except RCLError as exc:
            counters = self._counters_of
            counters.publish_errors += 1
            self._node.get_logger().warning(
                f"{pub.topic_name}: message not published ({str(exc).splitlines()[0]}); "
                f"{counters.publish_errors} in all", throttle_duration_sec=5.0)


def diagnostic_array(name: str, hardware_id: str, values: dict[str, str], problems: Sequence[str],
                     stamp: Any) -> DiagnosticArray:
    """One DiagnosticArray with one status: WARN with the problems joined by '; ', else OK."""
    status = DiagnosticStatus(
        level=DiagnosticStatus.WARN if problems else DiagnosticStatus.OK,
        name=name,
        message="; ".join(problems) or "ok",
        hardware_id=hardware_id,
        values=[KeyValue(key=k, value=val) for k, val in values.items()],
    )
    out = DiagnosticArray(status=[status])
    out.header.stamp = stamp
    return out
