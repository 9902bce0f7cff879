"""A mobile robot's recording with a known first-order velocity plant, as a ROS 1 bag and as rosbag2.

/cmd_vel  geometry_msgs/Twist (no header): linear.x = u[k], angular.z = 0.1 u[k]
/odom     nav_msgs/Odometry: twist.twist.linear.x = v[k] (child frame), pose yaw psi[k],
          twist.covariance[35] = 0.01 (k + 1), header.stamp = t[k]
/wheels   std_msgs/Float64MultiArray (no header): data = [u[k], v[k], -v[k]]

v[k + 1] = a v[k] + b u[k] with a = exp(-Ts / tau), b = gain (1 - a): the ZOH discretisation of
tau dv/dt = -v + gain u. Every topic is written at t[k] = t0 + k Ts (log time = stamp).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

TS, TAU, GAIN = 0.02, 0.5, 2.0


@dataclass
class Truth:
    """The simulated signals: u (K,), v (K,), yaw psi (K,), stamps t_ns (K,) int."""

    u: np.ndarray
    v: np.ndarray
    psi: np.ndarray
    t_ns: np.ndarray

    @property
    def pole(self) -> float:
        return float(np.exp(-TS / TAU))


def simulate(K: int = 1500, seed: int = 3, t0: float = 50.0) -> Truth:
    """Random steps held for 0.2-1 s driving the plant, plus a little output noise."""
    rng = np.random.default_rng(seed)
    u = np.empty(K)
    k = 0
    while k < K:
        n = int(rng.integers(10, 50))
        u[k:k + n] = rng.uniform(-1.0, 1.0)
        k += n
    a = np.exp(-TS / TAU)
    v = np.zeros(K)
    for k in range(K - 1):
        v[k + 1] = a * v[k] + GAIN * (1 - a) * u[k]
    v += 1e-4 * rng.standard_normal(K)
    psi = 0.3 * np.sin(2 * np.pi * 0.1 * TS * np.arange(K))
    t_ns = int(round(t0 * 1e9)) + np.arange(K, dtype=np.int64) * int(round(TS * 1e9))
    return Truth(u, v, psi, t_ns)


def _messages(store: object, truth: Truth, k: int, ros1: bool) -> dict[str, object]:
    """(topic -> message) of sample k in ``store``'s types."""
    T = store.types   # type: ignore[attr-defined]
    sec, nsec = divmod(int(truth.t_ns[k]), 1_000_000_000)
    stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header = (T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id="odom") if ros1 else
              T["std_msgs/msg/Header"](stamp=stamp, frame_id="odom"))
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    zero = V3(x=0.0, y=0.0, z=0.0)
    cmd = T["geometry_msgs/msg/Twist"](linear=V3(x=float(truth.u[k]), y=0.0, z=0.0),
                                       angular=V3(x=0.0, y=0.0, z=0.1 * float(truth.u[k])))
    psi = float(truth.psi[k])
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                       orientation=Q(x=0.0, y=0.0, z=np.sin(psi / 2), w=np.cos(psi / 2)))
    cov = np.zeros(36)
    cov[35] = 0.01 * (k + 1)
    odom = T["nav_msgs/msg/Odometry"](
        header=header, child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V3(x=float(truth.v[k]), y=0.0, z=0.0), angular=zero),
            covariance=cov))
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    wheels = T["std_msgs/msg/Float64MultiArray"](
        layout=layout, data=np.array([truth.u[k], truth.v[k], -truth.v[k]], dtype=np.float64))
    return {"/cmd_vel": cmd, "/odom": odom, "/wheels": wheels}


TYPES = {"/cmd_vel": "geometry_msgs/msg/Twist", "/odom": "nav_msgs/msg/Odometry",
         "/wheels": "std_msgs/msg/Float64MultiArray"}


def write_ros1(path: Path, truth: Truth) -> Path:
    """The recording as a ROS 1 bag (rosbags' ROS 1 writer, Noetic definitions) at ``path``."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as w:
        conns = {t: w.add_connection(t, ty, typestore=store) for t, ty in TYPES.items()}
        for k in range(len(truth.u)):
            for topic, msg in _messages(store, truth, k, ros1=True).items():
                w.write(conns[topic], int(truth.t_ns[k]), store.serialize_ros1(msg, TYPES[topic]))
    return path


def write_rosbag2(path: Path, truth: Truth, storage: str = "sqlite3", topics: tuple[str, ...] = tuple(TYPES)) -> Path:
    """The recording (only ``topics``) as a rosbag2 folder (rosbags' writer, latest ROS 2 definitions) at ``path``."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.LATEST)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=8, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, TYPES[t], typestore=store) for t in topics}
        for k in range(len(truth.u)):
            for topic, msg in _messages(store, truth, k, ros1=False).items():
                if topic in conns:
                    w.write(conns[topic], int(truth.t_ns[k]), store.serialize_cdr(msg, TYPES[topic]))
    return path
