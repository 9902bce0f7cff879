"""Supported message types, topic-type resolution, stamps and building output messages.

A channel's topic type is taken from ``topic_types`` (``TOPIC:pkg/msg/Type``) when given,
otherwise from the first field of its path, which is distinct for every supported type:

    =====================  =============================  =================================
    first field            type                           example channel
    =====================  =============================  =================================
    name/position/velocity sensor_msgs/msg/JointState     /arm/joint_states:velocity[0]
    /effort
    orientation,           sensor_msgs/msg/Imu            /uav/imu:linear_acceleration.y@world
    angular_velocity,
    linear_acceleration
    wrench                 geometry_msgs/msg/WrenchStamped /arm/motor_torque:wrench.torque.z
    point                  geometry_msgs/msg/PointStamped  /uav/position:point.y
    pose                   geometry_msgs/msg/PoseStamped   /uav/pose:pose.position.y
    twist                  geometry_msgs/msg/TwistStamped  /uav/twist:twist.linear.y
    vector                 geometry_msgs/msg/Vector3Stamped /uav/setpoint:vector.y
    data                   std_msgs/msg/Float64 (unstamped: the receive time is its stamp)
    =====================  =============================  =================================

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

from ..data.channels import Channel, ChannelError, field_names, read_channel, write_channel
from ..errors import KfEstimatorError

SUPPORTED = (
    "sensor_msgs/msg/JointState",
    "sensor_msgs/msg/Imu",
    "geometry_msgs/msg/WrenchStamped",
    "geometry_msgs/msg/PointStamped",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/TwistStamped",
    "geometry_msgs/msg/Vector3Stamped",
    "std_msgs/msg/Float64",
)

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


class MessageTypeError(KfEstimatorError):
    """An unsupported or inconsistent topic type; the message names topic and type."""


def normalise_type(name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type`` (must be supported)."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    full = "/".join(parts)
    if full not in SUPPORTED:
        raise MessageTypeError(f"message type {name!r} is not supported (supported: {', '.join(SUPPORTED)})")
    return full


def import_type(type_name: str) -> type:
    """The rclpy class of any installed ``pkg/msg/Type`` (or ``pkg/Type``); MessageTypeError if absent."""
    parts = type_name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise MessageTypeError(f"message type {type_name!r}: expected 'pkg/msg/Type'")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError):
        raise MessageTypeError(f"message type {type_name!r} is not installed (no Python module "
                               f"{parts[0]}.{parts[1]} with {parts[2]})") from None


def message_class(type_name: str) -> type:
    """The rclpy message class of a supported ``pkg/msg/Type`` name."""
    return import_type(normalise_type(type_name))


_BASES = {"double": "float64", "float": "float32", "boolean": "bool", "octet": "uint8", "byte": "uint8"}
_TYPESTORE: list[Any] = []   # rosbags' type store, made on first use


def typestore() -> Any:
    """rosbags' type store of the latest ROS 2 distribution (one per process)."""
    if not _TYPESTORE:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE.append(get_typestore(Stores.LATEST))
    return _TYPESTORE[0]


def rosbags_reader(type_name: str) -> Any:
    """``read(raw) -> message``: rosbags' CDR reader of ``type_name`` (little or big endian)
    that, unlike ``Typestore.deserialize_cdr``, accepts the up to 8 bytes rclpy's
    ``serialize_message`` may append (bags written with it carry them). Raises ValueError for
    bytes that are not plain CDR (e.g. XCDR2), KeyError for a type rosbags does not know."""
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


def infer_type(channel: Channel) -> str:
    """The message type a channel's first field implies (see module table)."""
    first = channel.path[0]
    if first not in FIRST_FIELD:
        raise MessageTypeError(
            f"channel {channel.text!r}: cannot tell the message type from field '{first}' "
            f"(known first fields: {', '.join(sorted(FIRST_FIELD))}); give it in topic_types")
    return FIRST_FIELD[first]


def check_field(cls: type, channel: Channel) -> None:
    """Raise ChannelError unless every named part of the channel's path exists in ``cls``."""
    obj: Any = cls()
    for i, part in enumerate(channel.path):
        if isinstance(part, int):
            if i != len(channel.path) - 1:
                return  # element of a sequence: cannot be checked on an empty default message
            continue
        if part not in field_names(obj):
            where = ".".join(map(str, channel.path[:i])) or cls.__name__
            raise ChannelError(f"channel {channel.text!r}: {where} has no field '{part}' "
                               f"(fields: {', '.join(field_names(obj))})")
        obj = getattr(obj, part)
    if channel.frame == "world" and "orientation" not in field_names(cls()):
        raise ChannelError(f"channel {channel.text!r}: '@world' needs a message with an orientation "
                           f"(sensor_msgs/msg/Imu), not {cls.__module__.split('.')[0]}/{cls.__name__}")


def resolve_types(channels: Sequence[Channel], overrides: dict[str, str]) -> dict[str, str]:
    """{topic: type} for all channels; every field is checked against its type."""
    out: dict[str, str] = {}
    for ch in channels:
        type_name = overrides.get(ch.topic) or infer_type(ch)
        if ch.topic in out and out[ch.topic] != type_name:
            raise MessageTypeError(f"topic {ch.topic}: channels imply two types, {out[ch.topic]} and {type_name}; "
                                   "give the type in topic_types")
        check_field(message_class(type_name), ch)
        out[ch.topic] = type_name
    return out


def has_header(cls: type) -> bool:
    """True when messages of ``cls`` carry a std_msgs/Header."""
    return "header" in field_names(cls())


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


class ChannelReader:
    """Reads ``channel`` from messages of a type whose field names were checked at start-up
    (:func:`check_field`) by plain attribute / index access; whatever fails there (an index out
    of range, a value that is no number) and ``@world`` channels go through
    :func:`~kf_estimator.data.channels.read_channel`, which raises the ChannelError naming it."""

    __slots__ = ("channel", "_getters")

    def __init__(self, channel: Channel) -> None:
        self.channel = channel
        self._getters: tuple[Any, ...] | None = None
        if channel.frame != "world":
            getters, names = [], []
            for part in channel.path:
                if isinstance(part, int):
                    if names:
                        getters.append(operator.attrgetter(".".join(names)))
                        names = []
                    getters.append(operator.itemgetter(part))
                else:
                    names.append(part)
            if names:
                getters.append(operator.attrgetter(".".join(names)))
            self._getters = tuple(getters)

    def read(self, msg: Any) -> float:
        """The float value of the channel in ``msg``; raises ChannelError when absent."""
        if self._getters is not None:
            obj = msg
            try:
                for get in self._getters:
                    obj = get(obj)
                return float(obj)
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
