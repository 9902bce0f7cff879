"""Message intake of an estimator node: topic groups, subscriptions, reading and checking one
message, and the steady-clock arrival times that let silent topics stop holding the reorder
buffer back (the time ordering itself is :mod:`kf_estimator.nodes.scheduler`'s).

Reading a message (:func:`read_message`) is plain Python on any object with the message's
fields; a message that cannot be used raises :class:`Rejected` with the reason it is counted
under (see :mod:`kf_estimator.nodes.diagnostics`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Sequence

from ..data.channels import Channel, ChannelError
from . import messages
from .errors import StartupError

#: the longest frame_id (characters) a node copies from an input message into its outputs
MAX_FRAME_ID = 256

@dataclass
class TopicGroup:
    """One topic of the model's channels: its type and the input / output channels it carries
    (model indices). ``type_name`` is empty while the type is not known yet (the node waits for
    it on the ROS graph); ``guessed``: the type is :func:`messages.guess_type`'s, still to be
    confirmed by the graph."""

    topic: str
    type_name: str = ""
    cls: type | None = None
    inputs: list[tuple[int, Channel]] = field(default_factory=list)
    outputs: list[tuple[int, Channel]] = field(default_factory=list)
    stamped: bool = True
    frame_id: str = ""
    readers: dict[Channel, messages.ChannelReader] = field(default_factory=dict)
    decoder: messages.Decoder | None = None   # the subscription's CDR bytes -> message
    long_frame_ids: int = 0                   # frame_ids longer than MAX_FRAME_ID, not copied
    guessed: bool = False

    def __post_init__(self) -> None:
        self.joint_state = False   # array lengths to check
        self._plan: tuple[list[tuple[int, messages.ChannelReader]], ...] | None = None   # read_all's readers
        if self.type_name:
            self.set_type(self.type_name, self.guessed)

    @property
    def typed(self) -> bool:
        """True once the topic's type is known (and it can be subscribed)."""
        return bool(self.type_name)

    @property
    def channels(self) -> list[Channel]:
        return [ch for _, ch in self.inputs + self.outputs]

    def set_type(self, type_name: str, guessed: bool = False) -> None:
        """Read the topic as ``type_name`` from now on: its class, decoder, stamp rule and readers
        (raises MessageTypeError / ChannelError when a channel is not a numeric field of it)."""
        cls = messages.message_class(type_name)
        for ch in self.channels:
            messages.check_field(cls, ch)
        self.type_name, self.cls, self.guessed = type_name, cls, guessed
        self.stamped = messages.has_header_stamp(type_name)   # the start-up log's rule: a std_msgs/Header
        self.decoder = messages.Decoder(type_name, cls)
        self.joint_state = type_name == "sensor_msgs/msg/JointState"
        self.readers, self._plan, self.frame_id = {}, None, ""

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


def topic_groups(inputs: Sequence[Channel], outputs: Sequence[Channel], topic_types: Sequence[str],
                 found: dict[str, str] | None = None) -> dict[str, TopicGroup]:
    """Topic -> its :class:`TopicGroup` for the model's input and output channels, in first-use order,
    typed as :func:`messages.known_types` finds them (untyped groups wait for the graph's type).

    Parameters
    ----------
    inputs, outputs
        The channels of the model's inputs / outputs (model order).
    topic_types
        ``TOPIC:pkg/msg/Type`` entries (they come first).
    found
        {topic: type} found for the topics (the recording's in a replay, the ROS graph's).

    Raises StartupError naming the channel parameters when a type is unknown or inconsistent.
    """
    groups: dict[str, TopicGroup] = {}
    for role, channels in (("inputs", inputs), ("outputs", outputs)):
        for i, ch in enumerate(channels):
            getattr(groups.setdefault(ch.topic, TopicGroup(ch.topic)), role).append((i, ch))
    try:
        overrides = messages.parse_topic_types(topic_types)
        types, guessed = messages.known_types(list(inputs) + list(outputs), overrides, found)
        for topic, type_name in types.items():
            groups[topic].set_type(type_name, topic in guessed)
    except (messages.MessageTypeError, ChannelError) as exc:
        raise StartupError(f"parameter 'inputs'/'outputs': {exc}") from None
    return groups


class Rejected(Exception):
    """A message that cannot be used: ``reason`` (a diagnostics reject reason) and what was wrong."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason


def read_message(group: TopicGroup, msg: Any, clock_ns: Callable[[], int]) -> tuple[int, Payload, int]:
    """(stamp ns, payload, number of non-finite values dropped) of one message of ``group``.

    An unstamped type takes ``clock_ns()`` (the node clock on arrival). The non-finite values of
    a message with some finite ones are dropped; raises :class:`Rejected` (reasons
    ``bad_length``, ``missing_field``, ``non_finite``, ``bad_stamp``: zero, negative or
    nanosec >= 1e9) when it cannot be used. The group learns the frame_id of the first stamped
    message whose frame_id has at most MAX_FRAME_ID characters (longer ones are counted in
    ``group.long_frame_ids``, the message is used).
    """
    if group.joint_state:
        bad = messages.length_mismatch(msg)
        if bad:
            raise Rejected("bad_length", bad)
    try:
        ins, outs = group.read_all(msg)
    except ChannelError as exc:
        raise Rejected("missing_field", str(exc)) from None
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
            raise Rejected("non_finite", f"no finite value in {[x for _, x in ins + outs]}")
        ins = [(i, x) for i, x in ins if isfinite(x)]
        outs = [(i, x) for i, x in outs if isfinite(x)]
    if group.stamped:   # the type has a std_msgs/Header (has_header_stamp in set_type)
        t = msg.header.stamp
        nanosec = t.nanosec
        if nanosec >= 1_000_000_000:
            raise Rejected("bad_stamp", f"header stamp nanosec {nanosec} is not below 1e9")
        stamp = t.sec * 1_000_000_000 + nanosec
    else:
        stamp = clock_ns()
    if stamp is None or stamp <= 0:
        raise Rejected("bad_stamp", f"header stamp {stamp} ns is not set" if group.stamped else
                       f"arrival time {stamp} ns: the node clock has not started (use_sim_time before /clock)")
    if group.stamped and not group.frame_id:
        frame = msg.header.frame_id
        if len(frame) <= MAX_FRAME_ID:
            group.frame_id = frame
        else:
            group.long_frame_ids += 1
    return stamp, _new_payload(Payload, (group, ins, outs)), n_bad


class Arrivals:
    """Steady-clock arrival times per topic and the flush_timeout rule for silent topics.

    A topic is silent when it has delivered nothing for ``flush_timeout`` s of steady-clock time
    (counted from the timeline's first message for a topic that has not delivered in it); a
    silent topic does not hold the reorder buffer's release back. ``flush_timeout`` 0: never.

    Silence is judged by the node's idle timer only (:attr:`quiet`, until the topic delivers
    again), never while messages are being taken: an executor working through a backlog one
    subscription at a time (the EventsExecutor) leaves the other topics' messages queued, and
    they are late, not silent. While the executor is that busy, the timer runs late and judges
    nothing.
    """

    def __init__(self, topics: Sequence[str], flush_timeout: float) -> None:
        self.topics = list(topics)
        self.flush_timeout = float(flush_timeout)
        self.last = -math.inf                 # steady-clock time of the last message of any topic
        self.of: dict[str, float] = {}        # topic -> steady-clock time of its last message
        self.start: float | None = None       # steady-clock time of the timeline's first message
        self._oldest_ref = -math.inf          # silent()'s bound: the oldest reference time it saw
        self.quiet: list[str] = []            # the topics the idle timer last found silent, until they deliver

    def arrived(self, topic: str, now: float) -> None:
        """A message of ``topic`` at steady-clock time ``now`` (s)."""
        self.last = now
        self.of[topic] = now
        if self.start is None:
            self.start = now
        if self.quiet and topic in self.quiet:
            self.quiet = [t for t in self.quiet if t != topic]

    def new_timeline(self, start: float | None) -> None:
        """The timeline restarts at ``start`` (None: at the next message)."""
        self.start = start

    def silent(self, now: float) -> list[str]:
        """Topics without a message for flush_timeout s at steady-clock time ``now``.

        The oldest reference time of the last look bounds them all (arrivals and timeline starts
        only grow), so while ``now`` is within flush_timeout of it no topic is looked at."""
        timeout = self.flush_timeout
        start = self.start
        if timeout <= 0 or start is None or now - self._oldest_ref < timeout:
            return []
        arrival = self.of
        out = []
        oldest = math.inf
        for t in self.topics:
            last = arrival.get(t, 0.0)
            ref = last if last > start else start
            if now - ref >= timeout:
                out.append(t)
            if ref < oldest:
                oldest = ref
        self._oldest_ref = oldest
        return out


def subscribe(node: Any, group: TopicGroup, qos: Any, on_raw: Callable[[TopicGroup, bytes], None],
              on_incompatible_qos: Callable[[TopicGroup, Any], None], overrides: Any = None) -> Any:
    """A raw subscription of ``node`` to ``group``'s topic: its callback gets the CDR bytes and
    calls ``on_raw(group, raw)`` (which decodes them with ``group.decoder``); rclpy's
    requested-incompatible-QoS event calls ``on_incompatible_qos(group, info)``; ``overrides``:
    rclpy QoSOverridingOptions (the ``qos_overrides.<topic>.subscription.*`` parameters)."""
    from rclpy.event_handler import SubscriptionEventCallbacks

    events = SubscriptionEventCallbacks(incompatible_qos=lambda info: on_incompatible_qos(group, info))
    return node.create_subscription(group.cls, group.topic, lambda raw: on_raw(group, raw),
                                    qos, event_callbacks=events, raw=True, qos_overriding_options=overrides)


def still_untyped(groups: Sequence[TopicGroup]) -> list[str]:
    """The topics whose type is not known yet or only guessed (the graph is asked for them)."""
    return [g.topic for g in groups if not g.typed or g.guessed]


def type_from_graph(node: Any, groups: Sequence[TopicGroup]
                    ) -> tuple[list[tuple[TopicGroup, str]], list[str], list[str]]:
    """One look at the ROS graph (rclpy ``node``) for the untyped or guessed ``groups``: (groups given
    a new type with their previous one, '' when untyped; one line per advertised type the channels
    do not fit; topics still untyped). A guess the graph confirms is kept (no longer guessed).
    Raises MessageTypeError when a topic's publishers advertise several types."""
    by_topic = {g.topic: g for g in groups}
    pending = still_untyped(groups)
    retyped, refused = [], []
    for topic, type_name in messages.graph_types(node, pending).items():
        group = by_topic[topic]
        old = group.type_name
        if old == type_name:
            group.guessed = False
            continue
        try:
            group.set_type(type_name)
        except (messages.MessageTypeError, ChannelError) as exc:
            refused.append(f"{topic}: advertised as {type_name}, which the channels do not fit ({exc}); "
                           "not subscribed")
            continue
        retyped.append((group, old))
    return retyped, refused, [t for t in pending if not by_topic[t].typed]


def intake_log(groups: Sequence[TopicGroup], replay: bool, wait_s: float, qos: str, depth: int
               ) -> list[tuple[bool, str]]:
    """The start-up log lines (warning?, text): each topic's type origin and stamp rule, and the
    QoS caveat of a reliable subscription with a finite history."""
    out = []
    for g in groups:
        if not g.typed:
            out.append((True, f"{g.topic}: no type yet (not in topic_types, no publisher on the graph after "
                              f"{wait_s:g} s); subscribed when a publisher appears"))
            continue
        origin = "guessed from the field, checked on the graph" if g.guessed else "known"
        out.append((False, f"{messages.stamp_source(g.topic, g.type_name, replay)} (type {origin})"))
    if qos == "reliable" and depth > 0:
        out.append((True, f"qos 'reliable' with qos_depth {depth}: a publisher faster than the node overflows "
                          "the subscription's history and messages are lost (qos_depth 0 keeps all)"))
    return out


def type_mismatches(node: Any, groups: Sequence[TopicGroup]) -> list[str]:
    """Subscribed topics that someone publishes with another type (they never reach ``node``)."""
    out = []
    for group in groups:
        if not group.typed:
            continue
        others = sorted({i.topic_type for i in node.get_publishers_info_by_topic(group.topic)} - {group.type_name})
        if others:
            out.append(f"{group.topic} is published as {', '.join(others)}, expected {group.type_name}")
    return out


class NameClash:
    """Another node with the fully qualified name of ``node`` in the graph (two nodes publishing
    the same outputs): looked for by a timer at CHECK_EVERY s until CHECK_FOR s after start-up
    (discovery takes a moment; start-up does not wait), warned once and named on /diagnostics.
    A clash counts when two consecutive looks see it: a node that has just stopped (a restart
    under the same name) stays in the graph until its participant's removal has propagated.
    Once found, the looks go on until two in a row no longer see it (the other node stopped):
    then it is cleared, said in one log line, and the timer stops."""

    CHECK_EVERY = 0.5
    CHECK_FOR = 3.0

    def __init__(self, node: Any) -> None:
        self._node = node
        self.others = 0
        self._previous = 0
        self._checks = int(self.CHECK_FOR / self.CHECK_EVERY)
        self._timer = node.create_timer(self.CHECK_EVERY, self.check)

    def check(self) -> None:
        """One look at the graph (the timer's callback; cancelled after the last)."""
        node = self._node
        try:
            me = (node.get_name(), node.get_namespace())
            found = sum(1 for entry in node.get_node_names_and_namespaces() if tuple(entry) == me) - 1
        except Exception:   # the context is shutting down: nothing to say about the graph
            return
        self._checks -= 1
        # a count stands when two looks in a row agree: on a clash to come, the lower of the two;
        # on one that stands, the higher (it is gone when both see none)
        if not self.others:
            self.others = min(found, self._previous)
            if self.others:
                node.get_logger().warning(
                    f"{self.others} other node(s) named {node.get_fully_qualified_name()} in the graph: their "
                    "outputs and this node's go to the same topics; give each node its own name "
                    "(--ros-args -r __node:=NAME)")
            elif self._checks <= 0:
                self._timer.cancel()
        else:
            self.others = max(found, self._previous)
            if not self.others:
                node.get_logger().info(f"no other node named {node.get_fully_qualified_name()} in the graph any more")
                self._timer.cancel()
        self._previous = found

    def stop(self) -> None:
        """Destroy the timer (lifecycle cleanup); a cancelled or already destroyed one is fine."""
        self._node.destroy_timer(self._timer)

    def notes(self) -> list[str]:
        """The standing problem for /diagnostics, if any."""
        if not self.others:
            return []
        return [f"{self.others} other node(s) named {self._node.get_fully_qualified_name()} in the graph"]
