"""Where a node's input topics get their types and subscriptions: a mixin of the node class.

A topic's type comes, in this order, from ``topic_types``, from the recording a ``replay``
feeds (``recording_types``), or from the ROS graph: a live node waits up to :data:`TYPE_WAIT`
s at activation for the publishers to advertise the untyped topics' types, then looks at the
graph every :data:`GRAPH_POLL` s (steady time) until every topic is typed; a topic whose
publisher appears later is subscribed then. A demo-type guess
(:func:`~kf_estimator.nodes.messages.guess_type`) is checked against the graph the same way
and re-subscribed when the graph advertises another type.

:class:`TypedSubscriptions` uses the node's ``groups``, ``values``, ``outputs``, ``_lock``,
``_activity``, ``_recording``, ``_on_raw``, ``_on_incompatible_qos``, ``_guarded``, ``_warn``
and ``get_logger``.
"""
from __future__ import annotations

import time
from typing import Any

from rclpy.clock import Clock, ClockType

from . import messages
from .intake import TopicGroup, intake_log, still_untyped, subscribe, type_from_graph
from .transport import input_qos, qos_overrides

TYPE_WAIT = 2.0     # s a live node waits at activation for the graph to advertise the untyped topics' types
GRAPH_POLL = 0.25   # s between the looks at the graph for topics still untyped or only guessed


class TypedSubscriptions:
    """Subscriptions in each topic's own type, typed from the parameters, a recording or the graph."""

    groups: dict[str, TopicGroup]
    values: dict[str, Any]
    _recording: dict[str, str] | None

    @property
    def input_subscriptions(self) -> list[Any]:
        """The node's subscriptions, one per typed topic."""
        return list(self._topic_subs.values())

    def _subscribe(self, group: TopicGroup) -> None:
        """Subscribe ``group``'s topic in its type (replacing a subscription in another type); a
        profile each, since rclpy writes a topic's qos_overrides into the profile it is given."""
        old = self._topic_subs.pop(group.topic, None)
        if old is not None:
            self.destroy_subscription(old)
        v = self.values
        self._topic_subs[group.topic] = subscribe(self, group, input_qos(v["qos"], v["qos_depth"]), self._on_raw,
                                                  self._on_incompatible_qos, overrides=qos_overrides())

    def _subscribe_typed(self) -> None:
        """Subscribe the typed topics; in a live node first wait up to TYPE_WAIT s for the graph to
        advertise the types of the untyped ones, and poll it afterwards for those still untyped or
        only guessed (:meth:`_poll_graph`)."""
        self._graph_timer = None
        if self._recording is None:
            deadline = time.monotonic() + TYPE_WAIT
            while any(not g.typed for g in self.groups.values()) and time.monotonic() < deadline:
                self._poll_graph()
                time.sleep(0.05)
        for g in self.groups.values():
            if g.typed and g.topic not in self._topic_subs:
                self._subscribe(g)
        if self._recording is None and still_untyped(list(self.groups.values())):
            # steady time: with use_sim_time the node clock stands still until a /clock publisher,
            # which may itself wait for this node's subscriptions, starts
            self._graph_timer = self.create_timer(GRAPH_POLL, lambda: self._guarded("graph", self._poll_graph),
                                                  clock=Clock(clock_type=ClockType.STEADY_TIME))
            self._activity.append(self._graph_timer)

    def _unsubscribe_all(self) -> None:
        """Drop every input subscription (deactivation)."""
        for sub in self._topic_subs.values():
            self.destroy_subscription(sub)
        self._topic_subs = {}

    def _poll_graph(self) -> None:
        """Type the untyped or guessed topics whose publishers are on the graph (one look,
        :func:`~kf_estimator.nodes.intake.type_from_graph`): an untyped topic is subscribed, a
        guess the graph contradicts re-subscribed, one it confirms kept."""
        with self._lock:
            if not still_untyped(list(self.groups.values())):
                if self._graph_timer is not None:
                    self._graph_timer.cancel()
                return
            try:
                retyped, refused, waiting = type_from_graph(self, list(self.groups.values()))
            except messages.MessageTypeError as exc:
                self._warn(f"topic types: {exc}")
                return
            for text in refused:
                self.get_logger().error(text, throttle_duration_sec=10.0)
            for group, old in retyped:
                if self._graph_timer is not None or old:   # set-up is over (or a guess is replaced): subscribe now
                    self._subscribe(group)
                if group.outputs:
                    self.outputs.retype(group)
                self.get_logger().info(f"{group.topic}: type {group.type_name} advertised on the graph"
                                       + (f" (not the guessed {old}: re-subscribed)" if old else "")
                                       + f"; {messages.stamp_source(group.topic, group.type_name)}")
            if waiting and self._graph_timer is not None:
                self.get_logger().info(f"waiting for publishers of {waiting} on the ROS graph to tell their types "
                                       "(or give them in topic_types)", throttle_duration_sec=10.0)

    def _log_intake(self) -> None:
        """Log, per topic, where its type and its stamps come from, and the QoS caveat."""
        for warn, text in intake_log(list(self.groups.values()), self._recording is not None, TYPE_WAIT,
                                     self.values["qos"], self.values["qos_depth"]):
            if warn:   # two call sites: rclpy's logger keeps one severity per call site
                self.get_logger().warning(text)
            else:
                self.get_logger().info(text)
