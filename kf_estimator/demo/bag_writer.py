"""Write demo recordings as rosbag2 folders (rosbags' Writer) and build their messages.

Format: rosbag2 metadata version 8 with offered QoS profiles on every topic, sqlite3
storage, CDR serialisation. Version 8 (not rosbags' default 9) because Humble's ``ros2 bag``
parses the v8 QoS block; sqlite3 because it is the storage Humble installs by default (the
mcap plug-in is optional there).

Typestore: ``Stores.ROS2_HUMBLE`` — the oldest distribution the bags must play on. For the
four message types used here (sensor_msgs/JointState, sensor_msgs/Imu,
geometry_msgs/WrenchStamped, geometry_msgs/PointStamped) the Humble and Jazzy definitions,
and hence the CDR bytes and the RIHS01 type hashes written to the bag, are identical
(checked by the tests), so Jazzy reads the same bags without a type mismatch.

Determinism: nothing here reads the clock. The bag's timestamps are the messages' header
stamps, metadata.yaml holds only values derived from them, and SQLite writes the same file
for the same statements (checked by regenerating twice). Optional whole-file zstd
compression (``compress=True``) keeps large recordings small; rosbags and ``ros2 bag``
both decompress it transparently.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
#: rosbag2 metadata version written (8: readable by Humble's ros2 bag)
BAG_VERSION = 8

_ZERO = QosTime(sec=0, nsec=0)
#: offered QoS of every demo topic: reliable, volatile, keep last 10 (sensor-data publishers)
DEFAULT_QOS = Qos(
    history=QosHistory.KEEP_LAST, depth=10, reliability=QosReliability.RELIABLE,
    durability=QosDurability.VOLATILE, deadline=_ZERO, lifespan=_ZERO,
    liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=_ZERO,
    avoid_ros_namespace_conventions=False,
)


@dataclass(frozen=True)
class Topic:
    """One topic to write: name, message type (e.g. ``sensor_msgs/msg/Imu``) and
    ``messages`` as (timestamp ns, message object of TYPESTORE) pairs."""

    name: str
    msgtype: str
    messages: Sequence[tuple[int, Any]]


def write_bag(path: str | Path, topics: Sequence[Topic], *, compress: bool = False,
              custom_data: dict[str, str] | None = None, overwrite: bool = False) -> Path:
    """Write ``topics`` into the rosbag2 folder ``path``; returns the folder.

    Messages are written in timestamp order (ties: in the order of ``topics``). With
    ``overwrite`` an existing rosbag2 folder (one holding metadata.yaml) is replaced;
    any other existing path is refused.
    """
    path = Path(path)
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"bag '{path}': already exists (pass overwrite=True to replace it)")
        if not (path.is_dir() and (path / "metadata.yaml").is_file()):
            raise FileExistsError(f"bag '{path}': exists and is not a rosbag2 folder (no metadata.yaml); "
                                  "not replacing it")
        shutil.rmtree(path)
    order = sorted(
        ((int(stamp), ti, mi) for ti, topic in enumerate(topics) for mi, (stamp, _msg) in enumerate(topic.messages)),
    )
    writer = Writer(path, version=BAG_VERSION)
    if compress:
        writer.set_compression(CompressionMode.FILE, CompressionFormat.ZSTD)
    for key, value in sorted((custom_data or {}).items()):
        writer.set_custom_data(key, value)
    with writer:
        conns = [writer.add_connection(t.name, t.msgtype, typestore=TYPESTORE, offered_qos_profiles=[DEFAULT_QOS])
                 for t in topics]
        for stamp, ti, mi in order:
            topic = topics[ti]
            writer.write(conns[ti], stamp, TYPESTORE.serialize_cdr(topic.messages[mi][1], topic.msgtype))
    return path


# -- message builders (TYPESTORE classes) ------------------------------------------------
def _msg(name: str) -> Any:
    return TYPESTORE.types[name]


def header(stamp_ns: int, frame_id: str) -> Any:
    """std_msgs/Header with the stamp ``stamp_ns`` (ns since the epoch)."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    Time = _msg("builtin_interfaces/msg/Time")
    return _msg("std_msgs/msg/Header")(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id)


def _vector3(v: Sequence[float]) -> Any:
    return _msg("geometry_msgs/msg/Vector3")(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def joint_state(stamp_ns: int, frame_id: str, names: Sequence[str], position: Sequence[float],
                velocity: Sequence[float], effort: Sequence[float] = ()) -> Any:
    """sensor_msgs/JointState (rad, rad/s, N m per joint)."""
    return _msg("sensor_msgs/msg/JointState")(
        header=header(stamp_ns, frame_id), name=list(names),
        position=np.asarray(position, dtype=np.float64), velocity=np.asarray(velocity, dtype=np.float64),
        effort=np.asarray(effort, dtype=np.float64),
    )


def wrench_stamped(stamp_ns: int, frame_id: str, force: Sequence[float], torque: Sequence[float]) -> Any:
    """geometry_msgs/WrenchStamped (force N, torque N m)."""
    Wrench = _msg("geometry_msgs/msg/Wrench")
    return _msg("geometry_msgs/msg/WrenchStamped")(
        header=header(stamp_ns, frame_id), wrench=Wrench(force=_vector3(force), torque=_vector3(torque)))


def point_stamped(stamp_ns: int, frame_id: str, point: Sequence[float]) -> Any:
    """geometry_msgs/PointStamped (m)."""
    Point = _msg("geometry_msgs/msg/Point")
    return _msg("geometry_msgs/msg/PointStamped")(
        header=header(stamp_ns, frame_id), point=Point(x=float(point[0]), y=float(point[1]), z=float(point[2])))


def imu(stamp_ns: int, frame_id: str, quaternion_xyzw: Sequence[float], angular_velocity: Sequence[float],
        linear_acceleration: Sequence[float], *, orientation_covariance: Sequence[float] = (0.0,) * 9,
        angular_velocity_covariance: Sequence[float] = (0.0,) * 9,
        linear_acceleration_covariance: Sequence[float] = (0.0,) * 9) -> Any:
    """sensor_msgs/Imu: orientation body -> world (x, y, z, w), rate rad/s and specific force
    m/s^2 in the body frame, row-major 3 x 3 covariances (all zeros = unknown)."""
    q = quaternion_xyzw
    Quaternion = _msg("geometry_msgs/msg/Quaternion")
    return _msg("sensor_msgs/msg/Imu")(
        header=header(stamp_ns, frame_id),
        orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        orientation_covariance=np.asarray(orientation_covariance, dtype=np.float64),
        angular_velocity=_vector3(angular_velocity),
        angular_velocity_covariance=np.asarray(angular_velocity_covariance, dtype=np.float64),
        linear_acceleration=_vector3(linear_acceleration),
        linear_acceleration_covariance=np.asarray(linear_acceleration_covariance, dtype=np.float64),
    )
