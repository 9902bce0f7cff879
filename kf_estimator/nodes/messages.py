"""Any message type in the nodes: topic types, CDR decoding, field readers, stamps, output messages.

Every installed ROS message type and every numeric field path of it is a channel
(``TOPIC:FIELD[@world]``, :mod:`kf_estimator.data.channels`). Definitions come from rosbags'
type store, extended with the installed ROS interface packages' own definitions
(:class:`kf_estimator.data.msgtypes.TypeCatalog`); Python message classes are imported only for
types the ament index lists (:func:`import_type`), never for an arbitrary name.

A topic's type is, in this order (:func:`known_types`): its ``topic_types`` entry
(``TOPIC:pkg/msg/Type``), the type found for it (in the recording, or advertised on the ROS graph:
:func:`graph_types`), and last the demo types' distinct first fields (:data:`FIRST_FIELD`), taken
only when the whole path is a field of that type; a node keeps checking a guessed topic on the
graph and re-subscribes it with the advertised type when that differs.

Stamps (:func:`stamp_source`): ``header.stamp`` where the type has a std_msgs/Header, else the
time of arrival (in a replay: the recording's receive time).

Predicted / innovation / forecast messages are built in the measurement's own type with
only the measured field (and the header) filled, via
:func:`kf_estimator.data.channels.write_channel`, into one reusable message per publisher
(:class:`ChannelMessage`).
"""
from __future__ import annotations

import importlib
import operator
from typing import Any, Sequence

from rclpy.serialization import deserialize_message

from ..data.channels import (
    Channel,
    ChannelError,
    orientation_path,
    read_channel,
    rotate_to_world,
    write_channel,
)
from ..data.msgtypes import MessageTypeError, default_catalog, is_installed_interface, normalise_type

#: the demo types' distinct first fields: the last resort of :func:`resolve_types`
FIRST_FIELD = {
    "name": "sensor_msgs/msg/JointState",
    "position": "sensor_msgs/msg/JointState",
    "velocity": "sensor_msgs/msg/JointState",
    "effort": "sensor_msgs/msg/JointState",
    "orientation": "sensor_msgs/msg/Imu",
    "angular_velocity": "sensor_msgs/msg/Imu",
    "linear_acceleration": "sensor_msgs/msg/Imu",
    "wrench": "geometry_msgs/msg/WrenchStamped",
    "point": "geometry_msgs/msg/PointStamped",
    "pose": "geometry_msgs/msg/PoseStamped",
    "twist": "geometry_msgs/msg/TwistStamped",
    "vector": "geometry_msgs/msg/Vector3Stamped",
    "data": "std_msgs/msg/Float64",
}


def import_type(type_name: str) -> type:
    """The rclpy class of an installed ``pkg/msg/Type`` (or ``pkg/Type``).

    Only a message the ament index lists under an installed ROS interface package is imported
    (a name read from a bag must not run the code of a Python module that happens to share it);
    raises MessageTypeError otherwise."""
    full = normalise_type(type_name)
    pkg, sub, name = full.split("/")
    if not is_installed_interface(full):
        raise MessageTypeError(f"message type {type_name!r} is not installed (no ROS interface package {pkg} "
                               f"with msg/{name} in the ament index)")
    try:
        return getattr(importlib.import_module(f"{pkg}.{sub}"), name)
    except (ImportError, AttributeError):
        raise MessageTypeError(f"message type {type_name!r}: the ament index lists it but its Python module "
                               f"{pkg}.{sub} has no {name}") from None


def message_class(type_name: str) -> type:
    """The rclpy message class of ``pkg/msg/Type`` (see :func:`import_type`)."""
    return import_type(type_name)


_BASES = {"double": "float64", "float": "float32", "boolean": "bool", "octet": "uint8", "byte": "uint8"}


def typestore() -> Any:
    """rosbags' type store of the process-wide catalog (latest ROS 2 distribution + installed definitions)."""
    return default_catalog().store


def rosbags_reader(type_name: str) -> Any:
    """``read(raw) -> message``: rosbags' CDR reader of ``type_name`` (little or big endian)
    that, unlike ``Typestore.deserialize_cdr``, accepts the up to 8 bytes rclpy's
    ``serialize_message`` may append (bags written with it carry them). Raises ValueError for
    bytes that are not plain CDR (e.g. XCDR2), MessageTypeError for a type without a definition."""
    default_catalog().ensure(type_name)
    store = typestore()
    msgdef = store.get_msgdef(type_name)
    le, be, cls = msgdef.deserialize_cdr_le, msgdef.deserialize_cdr_be, msgdef.cls

    def read(raw: bytes) -> Any:
        head = raw[:2]
        if head == b"\x00\x01":
            return le(raw[4:], 0, cls, store)[0]
        if head == b"\x00\x00":
            return be(raw[4:], 0, cls, store)[0]
        raise ValueError(f"{type_name}: not plain CDR (encapsulation {bytes(raw[:4]).hex()})")

    return read


def _rclpy_layout(type_text: str) -> Any:
    """A canonical form of an rclpy field type string (``sequence<double>``, ``double[9]``,
    ``std_msgs/Header``, ...): nested message types expanded into their fields."""
    if type_text.startswith("sequence<"):
        return ("seq", _rclpy_layout(type_text[9:-1].split(",")[0].strip()))
    if type_text.endswith("]"):
        inner, size = type_text[:-1].rsplit("[", 1)
        return ("array", _rclpy_layout(inner), int(size))
    if "/" in type_text:
        return _class_layout(import_type(type_text))
    base = type_text.split("<=")[0]
    return _BASES.get(base, base)


def _class_layout(cls: type) -> tuple:
    """The canonical layout of an rclpy message class: (field, layout) pairs."""
    return tuple((name, _rclpy_layout(t)) for name, t in cls.get_fields_and_field_types().items())


def _rosbags_layout(store: Any, node: tuple) -> Any:
    """The same canonical form of a rosbags field type (``(Nodetype, details)``)."""
    kind, detail = node
    name = getattr(kind, "name", str(kind))
    if name == "NAME":
        return tuple((f, _rosbags_layout(store, t)) for f, t in store.fielddefs[detail][1])
    if name == "BASE":
        return detail[0]
    if name == "ARRAY":
        return ("array", _rosbags_layout(store, detail[0]), int(detail[1]))
    if name == "SEQUENCE":
        return ("seq", _rosbags_layout(store, detail[0]))
    raise ValueError(f"field kind {name}")


class Malformed(Exception):
    """Bytes that neither CDR reader can read as a message of the topic's type."""


class Decoder:
    """CDR bytes of one topic type -> the message the node reads (``__call__``).

    rosbags' CDR reader when rosbags' type store has the type with the very field layout of the
    installed rclpy class (names, base types, array sizes, nested types: checked once here),
    else rclpy's ``deserialize_message``, which builds the message through a Python constructor
    per nested message and costs about three times as much (~25-60 us for a JointState or an
    Imu). The node reads both alike (same field names, :mod:`kf_estimator.data.channels`). Bytes
    rosbags cannot read go to rclpy's reader; bytes neither reads raise :class:`Malformed` and
    change nothing. SWITCH_AFTER messages in a row that only rclpy reads (another
    encapsulation, e.g. XCDR2 from some middleware) switch the decoder to rclpy's for good
    (:attr:`kind` says which one runs)."""

    SWITCH_AFTER = 8
    __slots__ = ("type_name", "cls", "kind", "_rosbags", "_misses")

    def __init__(self, type_name: str, cls: type, rosbags: bool = True) -> None:
        """``rosbags=False``: rclpy's deserialisation whatever the layouts."""
        self.type_name, self.cls = type_name, cls
        self._rosbags: Any = None
        self._misses = 0   # messages in a row that rosbags could not read and rclpy could
        same = False
        if rosbags:
            try:
                from rosbags.interfaces import Nodetype

                default_catalog().ensure(type_name)
                same = _rosbags_layout(typestore(), (Nodetype.NAME, type_name)) == _class_layout(cls)
                if same:
                    self._rosbags = rosbags_reader(type_name)
            except Exception:   # a type rosbags does not know, an rclpy type string not understood
                same = False
        self.kind = "rosbags" if same else "rclpy"

    def __call__(self, raw: bytes) -> Any:
        fast = self._rosbags
        if fast is not None:
            try:
                msg = fast(raw)
                self._misses = 0
                return msg
            except Exception:   # bytes rosbags does not read (ValueError, struct.error, SerdeError)
                pass
        try:
            msg = deserialize_message(raw, self.cls)
        except Exception as exc:   # rclpy's RMWError: no message of this type
            raise Malformed(f"{len(raw)} bytes are no CDR {self.type_name} ({str(exc).splitlines()[0]})") from None
        if fast is not None:
            self._misses += 1
            if self._misses >= self.SWITCH_AFTER:
                self._rosbags, self.kind = None, "rclpy"
        return msg


def parse_topic_types(entries: Sequence[str]) -> dict[str, str]:
    """``["TOPIC:pkg/msg/Type", ...]`` -> {topic: type}; raises MessageTypeError."""
    out = {}
    for entry in entries:
        topic, sep, type_name = entry.rpartition(":")
        if not sep or not topic:
            raise MessageTypeError(f"topic_types entry {entry!r}: expected 'TOPIC:pkg/msg/Type'")
        out[topic if topic.startswith("/") else "/" + topic] = normalise_type(type_name)
    return out


def guess_type(channel: Channel) -> str | None:
    """The demo type :data:`FIRST_FIELD` names for the channel's first field when the channel's whole
    path is a numeric field of it, else None."""
    type_name = FIRST_FIELD.get(str(channel.path[0]))
    if type_name is None:
        return None
    try:
        default_catalog().check_path(type_name, channel)
    except (ChannelError, MessageTypeError):
        return None
    return type_name


def infer_type(channel: Channel) -> str:
    """:func:`guess_type`, or MessageTypeError asking for the type in topic_types."""
    type_name = guess_type(channel)
    if type_name is None:
        raise MessageTypeError(
            f"channel {channel.text!r}: no type known for topic {channel.topic} (not in topic_types, not found "
            f"for it, and '{channel.field}' is not a field of a demo type); give it in topic_types "
            f"as '{channel.topic}:pkg/msg/Type'")
    return type_name


def check_field(type_name: str | type, channel: Channel) -> None:
    """Raise ChannelError unless the channel's path is a numeric field of the type (a ``pkg/msg/Type``
    name or an rclpy class), with an orientation next to it for ``@world``."""
    cls = type_name if isinstance(type_name, type) else None
    name = class_type_name(cls) if cls is not None else normalise_type(str(type_name))
    default_catalog().check_path(name, channel)
    if channel.frame == "world":
        orientation_path((cls or import_type(name))(), channel)


def class_type_name(cls: type) -> str:
    """``pkg/msg/Type`` of an rclpy message class (its module is ``pkg.msg._type``)."""
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


def known_types(channels: Sequence[Channel], overrides: dict[str, str], found: dict[str, str] | None = None,
                guess: bool = True) -> tuple[dict[str, str], set[str]]:
    """({topic: type}, guessed topics) for the channels whose topic has a type: from ``overrides``
    (topic_types), else ``found`` (the recording's or the ROS graph's type of the topic), else
    (``guess``) :func:`guess_type`; a topic with none of them is left out. Every field is checked
    against its type (raises MessageTypeError / ChannelError)."""
    found = found or {}
    out: dict[str, str] = {}
    guessed: set[str] = set()
    for ch in channels:
        given = overrides.get(ch.topic) or found.get(ch.topic)
        if given is None and ch.topic not in out and guess:
            given = guess_type(ch)
            if given is not None:
                guessed.add(ch.topic)
        if given is None:
            continue
        type_name = normalise_type(given)
        if ch.topic in out and out[ch.topic] != type_name:
            raise MessageTypeError(f"topic {ch.topic}: channels imply two types, {out[ch.topic]} and {type_name}; "
                                   "give the type in topic_types")
        out[ch.topic] = type_name
    for ch in channels:   # every channel of a typed topic, also those before the one that told the type
        if ch.topic in out:
            check_field(import_type(out[ch.topic]), ch)
    return out, guessed


def resolve_types(channels: Sequence[Channel], overrides: dict[str, str],
                  found: dict[str, str] | None = None) -> dict[str, str]:
    """{topic: type} for all channels, as :func:`known_types` finds them; a topic without one
    raises :func:`infer_type`'s MessageTypeError."""
    out, _ = known_types(channels, overrides, found)
    for ch in channels:
        if ch.topic not in out:
            infer_type(ch)
    return out


def graph_types(node: Any, topics: Sequence[str]) -> dict[str, str]:
    """{topic: type} of the ``topics`` whose publishers are on the ROS graph (rclpy ``node``; their
    advertised type, subscriptions not counted); a topic published with several types raises
    MessageTypeError naming them, one without a publisher (yet) is left out."""
    out: dict[str, str] = {}
    for topic in topics:
        types = sorted({info.topic_type for info in node.get_publishers_info_by_topic(topic)})
        if len(types) > 1:
            raise MessageTypeError(f"topic {topic}: publishers advertise several types ({', '.join(types)}); "
                                   "give the one to read in topic_types")
        if types:
            out[topic] = normalise_type(types[0])
    return out


def has_header_stamp(type_name: str) -> bool:
    """True when ``pkg/msg/Type`` has a top-level std_msgs/Header (its ``header.stamp`` stamps a message)."""
    return default_catalog().has_header_stamp(type_name)


def stamp_source(topic: str, type_name: str, replay: bool = False) -> str:
    """One line for the start-up log: what stamps the messages of ``topic``."""
    if has_header_stamp(type_name):
        return f"{topic} ({type_name}): stamped by header.stamp"
    when = "the recording's receive time" if replay else "the node clock's time of arrival"
    return f"{topic} ({type_name}): no header, stamped by {when}"


JOINT_ARRAYS = ("name", "position", "velocity", "effort")


def length_mismatch(msg: Any) -> str | None:
    """For a sensor_msgs/JointState (rclpy's or rosbags' message): a description of its
    disagreeing array lengths, else None.

    The message's own convention: every non-empty one of name, position, velocity and effort
    has one entry per joint; an empty array means "not present".
    """
    try:
        lengths = (len(msg.name), len(msg.position), len(msg.velocity), len(msg.effort))
    except AttributeError:
        return None
    first = 0
    for n in lengths:
        if n and n != first:
            if first:
                break
            first = n
    else:
        return None   # every non-empty array has the same length
    shown = ", ".join(f"{a} {n}" for a, n in zip(JOINT_ARRAYS, lengths))
    return f"JointState arrays disagree in length ({shown}; empty = not present)"


def _getters(path: Sequence[str | int]) -> tuple[Any, ...]:
    """operator getters walking ``path``: one attrgetter per run of names, one itemgetter per index."""
    getters, names = [], []
    for part in path:
        if isinstance(part, int):
            if names:
                getters.append(operator.attrgetter(".".join(names)))
                names = []
            getters.append(operator.itemgetter(part))
        else:
            names.append(part)
    if names:
        getters.append(operator.attrgetter(".".join(names)))
    return tuple(getters)


class ChannelReader:
    """Reads ``channel`` from messages of a type whose field path was checked at start-up
    (:func:`check_field`) by plain attribute / index access; ``@world`` rotates the vector by the
    orientation :func:`~kf_estimator.data.channels.orientation_path` finds in the first message's
    type. Whatever fails there (an index out of range, a value that is no number) goes through
    :func:`~kf_estimator.data.channels.read_channel`, which raises the ChannelError naming it."""

    __slots__ = ("channel", "_getters", "_vector", "_quaternion", "_component", "_cls")

    def __init__(self, channel: Channel) -> None:
        self.channel = channel
        world = channel.frame == "world"
        self._getters: tuple[Any, ...] | None = None if world else _getters(channel.path)
        self._vector = _getters(channel.path[:-1]) if world else ()
        self._quaternion: tuple[Any, ...] = ()
        self._component = "xyz".find(str(channel.path[-1])) if world else -1
        self._cls: type | None = None   # the class whose orientation path _quaternion walks

    def read(self, msg: Any) -> float:
        """The float value of the channel in ``msg``; raises ChannelError when absent."""
        try:
            if self._getters is not None:
                obj = msg
                for get in self._getters:
                    obj = get(obj)
                return float(obj)
            if self._component >= 0:
                if type(msg) is not self._cls:
                    self._quaternion, self._cls = _getters(orientation_path(msg, self.channel)), type(msg)
                vec = quat = msg
                for get in self._vector:
                    vec = get(vec)
                for get in self._quaternion:
                    quat = get(quat)
                return rotate_to_world(quat, (float(vec.x), float(vec.y), float(vec.z)))[self._component]
        except (AttributeError, IndexError, KeyError, TypeError, ValueError):
            pass
        return read_channel(msg, self.channel)


def set_stamp(msg: Any, t_ns: int, frame_id: str) -> None:
    """Fill ``msg.header`` (when there is one) with time ``t_ns`` and ``frame_id``."""
    header = getattr(msg, "header", None)
    if header is not None:
        header.stamp.sec, header.stamp.nanosec = divmod(int(t_ns), 1_000_000_000)
        header.frame_id = frame_id


class ChannelMessage:
    """One reusable ``cls`` message for ``channel``: :meth:`fill` writes the value and the header
    into the same object each time (rclpy serialises a message when it is published, so one
    object per publisher is safe and saves building a message per step)."""

    __slots__ = ("msg", "channel")

    def __init__(self, cls: type, channel: Channel) -> None:
        self.msg: Any = cls()
        self.channel = channel

    def fill(self, value: float, t_ns: int, frame_id: str) -> Any:
        """The message with ``channel``'s field = ``value`` and the header at ``t_ns`` / ``frame_id``."""
        set_stamp(self.msg, t_ns, frame_id)
        write_channel(self.msg, self.channel, value)
        return self.msg
