"""Channel specifications ``TOPIC:FIELD[@world]`` and reading a value out of a message.

A channel names one scalar signal carried by a topic::

    /robot_arm/joint_states:velocity[0]        sensor_msgs/JointState, first velocity
    /robot_arm/motor_torque:wrench.torque.z    geometry_msgs/WrenchStamped
    /uav/position:point.y                      geometry_msgs/PointStamped
    /uav/imu:linear_acceleration.y@world       sensor_msgs/Imu, rotated body -> world
    /cmd_vel:linear.x                          geometry_msgs/Twist (unstamped)
    /odom:twist.twist.linear.x@world           nav_msgs/Odometry, child frame -> header frame
    /odom:twist.covariance[35]                 fixed array element
    /cmd:data[1]                               std_msgs/Float64MultiArray, sequence element

``@world`` rotates the vector holding the component by the orientation quaternion nearest to
it in the message (:func:`orientation_path`): Imu's ``orientation``, Odometry's
``pose.pose.orientation`` for ``twist.twist.*``.

The same code reads rosbags' deserialised messages and rclpy messages (both expose
attributes by field name and sequences by index), and writes rclpy messages for the
nodes' predicted/innovation topics. In a CSV file a channel is a column name.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from .errors import DataError

_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")
_INDEX = re.compile(r"\[(\d+)\]")
FRAMES = ("world",)


class ChannelError(DataError):
    """A channel string that cannot be parsed or a field that a message does not have."""


@dataclass(frozen=True)
class Channel:
    """One scalar signal: ``topic`` (absolute name), ``path`` of attribute names / indices,
    and an optional ``frame`` (``"world"``: rotate a body-frame vector by the message's
    orientation quaternion before taking the component)."""

    topic: str
    path: tuple[str | int, ...]
    frame: str | None = None
    text: str = ""

    @property
    def field(self) -> str:
        """The field path as written, without the frame suffix (e.g. ``velocity[0]``)."""
        out = ""
        for part in self.path:
            out += f"[{part}]" if isinstance(part, int) else (("." if out else "") + part)
        return out

    @property
    def name(self) -> str:
        """A short, topic-safe name: last topic component + field (``joint_states_velocity_0``)."""
        base = self.topic.strip("/").split("/")[-1] if self.topic else ""
        fieldname = re.sub(r"[^A-Za-z0-9]+", "_", self.field).strip("_")
        return "_".join(x for x in (base, fieldname) if x)


def parse_channel(text: str, *, need_topic: bool = True) -> Channel:
    """Parse ``TOPIC:FIELD[@frame]``; raises ChannelError naming what is wrong."""
    if not isinstance(text, str) or not text.strip():
        raise ChannelError(f"channel: expected 'TOPIC:FIELD' (e.g. /robot_arm/joint_states:velocity[0]), "
                           f"found {text!r}")
    raw = text.strip()
    frame = None
    if "@" in raw:
        raw, frame = raw.rsplit("@", 1)
        if frame not in FRAMES:
            raise ChannelError(f"channel {text!r}: unknown frame '@{frame}' "
                               f"(supported: {', '.join('@' + f for f in FRAMES)})")
    if ":" in raw:
        topic, fieldpath = raw.rsplit(":", 1)
    elif need_topic:
        raise ChannelError(f"channel {text!r}: expected 'TOPIC:FIELD' with a ':' between topic and field")
    else:
        topic, fieldpath = "", raw
    if need_topic and not re.fullmatch(r"/?[A-Za-z_~][A-Za-z0-9_/~]*", topic or ""):
        raise ChannelError(f"channel {text!r}: '{topic}' is not a valid topic name")
    if topic and not topic.startswith("/") and not topic.startswith("~"):
        topic = "/" + topic
    path: list[str | int] = []
    for part in fieldpath.split("."):
        match = _PART.match(part)
        if not match:
            raise ChannelError(f"channel {text!r}: field '{fieldpath}' is not a path like 'a.b[0].c'")
        path.append(match.group(1))
        path.extend(int(i) for i in _INDEX.findall(match.group(2)))
    if frame == "world" and len(path) < 2:
        raise ChannelError(f"channel {text!r}: '@world' needs a vector component such as linear_acceleration.y")
    return Channel(topic=topic, path=tuple(path), frame=frame, text=text.strip())


_FIELDS: dict[type, tuple[str, ...]] = {}   # message class -> its field names (rclpy and rosbags types)


def field_names(msg: Any) -> tuple[str, ...]:
    """Field names of a message object (rclpy: get_fields_and_field_types; rosbags: dataclass;
    looked up once per class), else its public attributes."""
    cls = type(msg)
    names = _FIELDS.get(cls)
    if names is not None:
        return names
    if hasattr(msg, "get_fields_and_field_types"):
        names = _FIELDS[cls] = tuple(msg.get_fields_and_field_types())
    elif hasattr(msg, "__dataclass_fields__"):
        names = _FIELDS[cls] = tuple(f for f in msg.__dataclass_fields__ if f != "__msgtype__")
    else:   # a plain object: its attributes may differ per instance
        names = tuple(a for a in dir(msg) if not a.startswith("_"))
    return names


def is_message(obj: Any) -> bool:
    """True for an rclpy or a rosbags message object (not a number, string or array)."""
    return hasattr(obj, "get_fields_and_field_types") or hasattr(obj, "__dataclass_fields__")


def _walk(msg: Any, path: tuple[str | int, ...], channel: Channel) -> Any:
    obj = msg
    for i, part in enumerate(path):
        if isinstance(part, int):
            try:
                obj = obj[part]
            except (IndexError, TypeError, KeyError):
                size = len(obj) if hasattr(obj, "__len__") else "no"
                raise ChannelError(f"channel {channel.text!r}: index [{part}] out of range ({size} elements)") from None
        else:
            if part not in field_names(obj):
                where = ".".join(map(str, path[:i])) or "message"
                raise ChannelError(
                    f"channel {channel.text!r}: {where} has no field '{part}' (fields: {', '.join(field_names(obj))})"
                )
            obj = getattr(obj, part)
    return obj


def rotate_to_world(orientation: Any, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """``v`` (3,) rotated body -> world by a geometry_msgs/Quaternion-like ``orientation`` (x, y, z, w),
    normalised first (as scipy's ``Rotation.from_quat``, the tests' oracle); raises ChannelError for
    a non-finite or zero quaternion. Closed form ``v + w t + q x t`` with ``t = 2 q x v`` (q the
    vector part): a scipy Rotation costs ~30 us per message, this ~2 us."""
    x, y, z, w = orientation.x, orientation.y, orientation.z, orientation.w
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or norm < 1e-9:
        raise ChannelError(f"orientation quaternion {[x, y, z, w]} is not a finite non-zero quaternion")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


_QUATERNION = ("x", "y", "z", "w")
_ORIENTATION: dict[tuple[type, tuple[str | int, ...]], tuple[str, ...]] = {}   # (class, vector path) -> path


def _quaternions(obj: Any, prefix: tuple[str, ...], skip: str | None) -> list[tuple[str, ...]]:
    """Paths (below ``obj``, through nested messages, not into sequences) of the quaternions nearest
    to ``obj``: breadth first, so only the shallowest ones are returned."""
    level = [(obj, prefix)]
    while level:
        found, deeper = [], []
        for node, path in level:
            for name in field_names(node):
                if path == prefix and name == skip:
                    continue
                child = getattr(node, name)
                if not is_message(child):
                    continue
                if field_names(child) == _QUATERNION:
                    found.append(path + (name,))
                else:
                    deeper.append((child, path + (name,)))
        if found:
            return found
        level = deeper
    return []


def orientation_path(msg: Any, channel: Channel) -> tuple[str, ...]:
    """The field path of the orientation quaternion ``@world`` rotates ``channel``'s vector by.

    Searched from the vector's parent outwards (each ancestor's other fields, nearest first); the
    first level holding a quaternion must hold exactly one. Looked up once per message class;
    raises ChannelError when there is none or the nearest are several (no guess between them)."""
    key = (type(msg), channel.path)
    path = _ORIENTATION.get(key)
    if path is not None:
        return path
    vector = channel.path[:-1]
    for depth in range(len(vector) - 1, -1, -1):
        if any(isinstance(p, int) for p in vector[:depth]):
            continue   # inside a sequence element: no fixed ancestor to search from
        parent = msg
        for part in vector[:depth]:
            parent = getattr(parent, part)
        found = _quaternions(parent, tuple(vector[:depth]), str(vector[depth]))   # type: ignore[arg-type]
        if len(found) > 1:
            raise ChannelError(f"channel {channel.text!r}: '@world' finds several orientations at the same distance "
                               f"({', '.join('.'.join(f) for f in found)}); none is taken")
        if found:
            path = _ORIENTATION[key] = found[0]
            return path
    raise ChannelError(f"channel {channel.text!r}: '@world' needs an orientation quaternion in the message "
                       f"(e.g. sensor_msgs/Imu orientation, nav_msgs/Odometry pose.pose.orientation); "
                       f"{type(msg).__name__} has none")


def read_channel(msg: Any, channel: Channel) -> float:
    """The float value of ``channel`` in ``msg``; raises ChannelError when absent.

    With ``@world`` the vector at ``path[:-1]`` is rotated body -> world by the orientation
    :func:`orientation_path` finds, and the component ``path[-1]`` (x, y or z) is returned.
    """
    if channel.frame == "world":
        vec = _walk(msg, channel.path[:-1], channel)
        comp = channel.path[-1]
        if comp not in ("x", "y", "z"):
            raise ChannelError(f"channel {channel.text!r}: '@world' needs a component x, y or z, found '{comp}'")
        quat = _walk(msg, orientation_path(msg, channel), channel)
        world = rotate_to_world(quat, (float(vec.x), float(vec.y), float(vec.z)))
        return world["xyz".index(comp)]
    value = _walk(msg, channel.path, channel)
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ChannelError(f"channel {channel.text!r}: field is not a number (found {type(value).__name__})") from None


def write_channel(msg: Any, channel: Channel, value: float) -> None:
    """Set the field of ``channel`` in an rclpy message (sequences are grown as needed).

    ``@world`` channels are written in the world frame (identity orientation is left as is).
    """
    path = channel.path
    obj = msg
    for i, part in enumerate(path[:-1]):
        nxt = path[i + 1]
        if isinstance(part, int):
            obj = obj[part]
        else:
            child = getattr(obj, part)
            if isinstance(nxt, int) and len(child) <= nxt:
                child = list(child) + [0.0] * (nxt + 1 - len(child))
                setattr(obj, part, child)
                child = getattr(obj, part)
            obj = child
    last = path[-1]
    if isinstance(last, int):
        obj[last] = float(value)
    else:
        setattr(obj, last, float(value))
