"""Real robots' topics: any message type and field, unstamped messages, ROS 1 bags, kinds told by content.

Oracles: the simulated first-order plant of test/_robot_bags.py (its values and its pole
exp(-Ts / tau)), scipy's Rotation for ``@world``, rclpy's own (de)serialisation and default messages.
"""
from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _robot_bags import TAU, TS, TYPES, simulate, write_ros1, write_rosbag2
from scipy.spatial.transform import Rotation

from kf_estimator.data.bag_reader import list_topics, read_series
from kf_estimator.data.channels import ChannelError, parse_channel
from kf_estimator.data.errors import DataError
from kf_estimator.data.msgtypes import MessageTypeError, TypeCatalog
from kf_estimator.data.sources import detect

PY = sys.executable
CHANNELS = ["/cmd_vel:linear.x", "/odom:twist.twist.linear.x", "/odom:twist.covariance[35]", "/wheels:data[1]",
            "/odom:twist.twist.linear.x@world", "/odom:twist.twist.linear.y@world"]


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    """(folder, truth): robot.bag (ROS 1), r2 (rosbag2 sqlite3), r2m (rosbag2 mcap) of one simulation."""
    folder = tmp_path_factory.mktemp("robot")
    truth = simulate(K=600)
    write_ros1(folder / "robot.bag", truth)
    write_rosbag2(folder / "r2", truth)
    write_rosbag2(folder / "r2m", truth, storage="mcap")
    return folder, truth


# -- kinds by content ---------------------------------------------------------------------------
def test_kind_is_told_by_content_not_by_name(robot, tmp_path):
    folder, _ = robot
    shutil.copy(folder / "robot.bag", tmp_path / "robot.csv")            # a ROS 1 bag under a CSV name
    shutil.copy(folder / "r2m" / "r2m.mcap", tmp_path / "lone.bag")      # an mcap file under a ROS 1 name
    (tmp_path / "data.bag").write_text("t,u,y\n0,1,2\n")                 # CSV text under a bag name
    assert detect(folder / "robot.bag") == "ros1" and detect(tmp_path / "robot.csv") == "ros1"
    assert detect(folder / "r2") == detect(folder / "r2" / "r2.db3") == detect(folder / "r2m" / "r2m.mcap") == "rosbag2"
    assert detect(tmp_path / "lone.bag") == "mcap" and detect(tmp_path / "data.bag") == "csv"
    assert [t.name for t in list_topics(tmp_path / "robot.csv")] == sorted(TYPES)
    assert {t.name: t.msgtype for t in list_topics(tmp_path / "lone.bag")} == TYPES


@pytest.mark.parametrize("content, found", [
    (b"\x7fELF\x02\x01\x01\x00" + bytes(64), r"not a CSV file, rosbag2 folder, ROS 1 bag or mcap file \(it starts "
                                             r"with b'\\x7fELF"),
    (b"#ROSBAG V1.2\n" + bytes(16), "a ROS 1 bag of format '#ROSBAG V1.2'; only '#ROSBAG V2.0' is read"),
    (b"SQLite format 3\x00" + bytes(84), "an SQLite database without the metadata.yaml"),
    (b"", "an empty file"),
])
def test_unknown_or_unreadable_files_say_what_they_hold(tmp_path, content, found):
    path = tmp_path / "x.bag"
    path.write_bytes(content)
    with pytest.raises(DataError, match=found):
        detect(path)
    with pytest.raises(DataError, match=found):
        list_topics(path)


def test_identify_reads_a_ros1_bag_and_finds_the_plants_pole(robot, tmp_path, capsys):
    """The issue's command: identify --data robot.bag on Twist / Odometry channels (no conversion)."""
    from kf_estimator.identification.cli import main
    from kf_estimator.model.model_file import load_model

    folder, truth = robot
    out = tmp_path / "m.yaml"
    code = main(["--data", str(folder / "robot.bag"), "--input", "/cmd_vel:linear.x",
                 "--output", "/odom:twist.twist.linear.x", "--method", "ss", "--order", "1", "--out", str(out),
                 "--quiet"])
    assert code == 0, capsys.readouterr().err
    model = load_model(out)
    assert model.Ts == pytest.approx(TS)
    assert abs(np.linalg.eigvals(model.A)[0] - truth.pole) < 1e-3
    assert truth.pole == pytest.approx(math.exp(-TS / TAU))


@pytest.mark.parametrize("name", ["robot.bag", "r2", "r2m"])
def test_every_kind_gives_the_simulated_signals(robot, name):
    folder, truth = robot
    series = {s.channel.text: s for s in read_series(folder / name, CHANNELS)}
    np.testing.assert_array_equal(series["/cmd_vel:linear.x"].values, truth.u)
    np.testing.assert_array_equal(series["/odom:twist.twist.linear.x"].values, truth.v)
    np.testing.assert_allclose(series["/odom:twist.covariance[35]"].values, 0.01 * np.arange(1, len(truth.u) + 1))
    np.testing.assert_array_equal(series["/wheels:data[1]"].values, truth.v)
    world = Rotation.from_euler("z", truth.psi[:, None]).apply(np.c_[truth.v, 0 * truth.v, 0 * truth.v])
    np.testing.assert_allclose(series["/odom:twist.twist.linear.x@world"].values, world[:, 0], atol=1e-12)
    np.testing.assert_allclose(series["/odom:twist.twist.linear.y@world"].values, world[:, 1], atol=1e-12)
    assert series["/cmd_vel:linear.x"].stamp_source == "receive time"
    assert series["/odom:twist.twist.linear.x"].stamp_source == "header"
    np.testing.assert_array_equal(series["/odom:twist.twist.linear.x"].t_ns, truth.t_ns)


def test_a_field_the_recording_lacks_is_named_before_reading(robot):
    folder, _ = robot
    with pytest.raises(ChannelError, match=r"TwistWithCovariance \(twist\) has no field 'linear' "
                                           r"\(fields: twist, covariance\)"):
        read_series(folder / "robot.bag", ["/odom:twist.linear.x"])
    with pytest.raises(ChannelError, match=r"twist.covariance has 36 elements, \[36\] is past its end"):
        read_series(folder / "r2", ["/odom:twist.covariance[36]"])


# -- a type only in a bag's own definitions ------------------------------------------------------
WHEELS_MSG = "std_msgs/Header header\nfloat64 left\nfloat64 right\nfloat64[2] current\n"


def _custom_bag(path: Path, type_name: str, definition: str, n: int = 20) -> None:
    """A rosbag2 folder with one topic /custom of a type defined only in it (rosbags' writer)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.LATEST)
    store.register(get_types_from_msg(definition, type_name))
    T = store.types
    with Writer(path, version=8) as w:
        conn = w.add_connection("/custom", type_name, typestore=store)
        for k in range(n):
            fields = {"left": 0.5 * k, "right": -0.25 * k, "current": np.array([k, 2.0 * k])}
            if "header" in definition:
                fields["header"] = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=10 + k,
                                                            nanosec=0), frame_id="base")
            else:
                fields = {"x": float(k)}
            w.write(conn, (10 + k) * 1_000_000_000, store.serialize_cdr(T[type_name](**fields), type_name))


def test_a_type_known_only_from_the_bag(tmp_path):
    from rosbags.highlevel import AnyReader

    from kf_estimator.nodes import messages

    bag = tmp_path / "custom"
    _custom_bag(bag, "robot_msgs/msg/WheelSpeeds", WHEELS_MSG)
    series = read_series(bag, ["/custom:right", "/custom:current[1]"])
    np.testing.assert_array_equal(series[0].values, -0.25 * np.arange(20))
    np.testing.assert_array_equal(series[1].values, 2.0 * np.arange(20))
    assert series[0].stamp_source == "header"
    catalog = messages.default_catalog()
    with pytest.raises(MessageTypeError, match="'robot_msgs/msg/WheelSpeeds' is unknown"):
        catalog.ensure("robot_msgs/msg/WheelSpeeds")
    with AnyReader([bag]) as reader:
        catalog.register(reader.typestore.fielddefs)   # the definitions a replay registers from its bag
        raws = [bytes(raw) for _, _, raw in reader.messages()]
    assert catalog.has_header_stamp("robot_msgs/msg/WheelSpeeds")
    assert catalog.check_path("robot_msgs/msg/WheelSpeeds", parse_channel("/custom:current[1]")) == "float64"
    read = messages.rosbags_reader("robot_msgs/msg/WheelSpeeds")
    reader_ = messages.ChannelReader(parse_channel("/custom:current[1]"))
    assert [reader_.read(read(raw)) for raw in raws] == [2.0 * k for k in range(20)]
    with pytest.raises(MessageTypeError, match="not installed"):
        messages.import_type("robot_msgs/msg/WheelSpeeds")


# -- nodes.messages on rclpy messages ------------------------------------------------------------
def _odometry(yaw: float, vx: float, vy: float):
    from nav_msgs.msg import Odometry

    m = Odometry()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 12, 345, "odom"
    m.child_frame_id = "base_link"
    m.pose.pose.orientation.z, m.pose.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
    m.twist.twist.linear.x, m.twist.twist.linear.y = vx, vy
    m.twist.covariance[35] = 0.125
    return m


def _imu(quat: tuple[float, float, float, float], acc: tuple[float, float, float]):
    from sensor_msgs.msg import Imu

    m = Imu()
    m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = quat
    m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = acc
    return m


def _case(name: str):
    """(type, message, {channel: expected value}) of the unit-tested types."""
    from geometry_msgs.msg import Twist
    from std_msgs.msg import Float64MultiArray

    if name == "twist":
        m = Twist()
        m.linear.x, m.angular.z = 0.75, -0.5
        return "geometry_msgs/msg/Twist", m, {"/cmd_vel:linear.x": 0.75, "/cmd_vel:angular.z": -0.5}
    if name == "odometry":
        yaw, vx, vy = 0.7, 1.5, -0.25
        world = Rotation.from_euler("z", yaw).apply([vx, vy, 0.0])
        return "nav_msgs/msg/Odometry", _odometry(yaw, vx, vy), {
            "/odom:twist.twist.linear.x": vx, "/odom:twist.covariance[35]": 0.125,
            "/odom:twist.twist.linear.x@world": world[0], "/odom:twist.twist.linear.y@world": world[1]}
    if name == "multiarray":
        m = Float64MultiArray()
        m.data = [3.0, -4.5, 6.0]
        return "std_msgs/msg/Float64MultiArray", m, {"/w:data[1]": -4.5, "/w:data[2]": 6.0}
    quat = (0.1, -0.2, 0.3, 0.9)
    world = Rotation.from_quat(quat).apply([0.5, -9.5, 1.0])
    return "sensor_msgs/msg/Imu", _imu(quat, (0.5, -9.5, 1.0)), {
        "/imu:linear_acceleration.y": -9.5, "/imu:linear_acceleration.z@world": world[2],
        "/imu:linear_acceleration.x@world": world[0]}


@pytest.mark.parametrize("name", ["twist", "odometry", "multiarray", "imu"])
def test_readers_of_any_type_through_the_nodes_decoder(name):
    from rclpy.serialization import serialize_message

    from kf_estimator.nodes import messages

    type_name, msg, expected = _case(name)
    cls = messages.message_class(type_name)
    decoder = messages.Decoder(type_name, cls)
    assert decoder.kind == "rosbags"   # the fast CDR path for every type rosbags knows
    decoded = decoder(serialize_message(msg))
    types = messages.resolve_types([parse_channel(c) for c in expected], {}, found={c.split(":")[0]: type_name
                                                                                   for c in expected})
    assert set(types.values()) == {type_name}
    for text, value in expected.items():
        ch = parse_channel(text)
        messages.check_field(cls, ch)
        reader = messages.ChannelReader(ch)
        assert reader.read(decoded) == pytest.approx(value, abs=1e-12), text
        assert reader.read(msg) == pytest.approx(value, abs=1e-12), text     # rclpy's own message reads alike
    assert messages.has_header_stamp(type_name) == (name in ("odometry", "imu"))


@pytest.mark.parametrize("name, channel", [("twist", "/cmd_vel:linear.x"), ("odometry", "/odom:twist.twist.linear.x"),
                                           ("multiarray", "/w:data[1]"), ("imu", "/imu:linear_acceleration.y")])
def test_output_message_in_the_measurements_type_with_only_field_and_header(name, channel):
    """The builder's message equals a default message of the type with the field and the header set by hand."""
    from kf_estimator.nodes import messages

    type_name, _, _ = _case(name)
    cls = messages.message_class(type_name)
    out = messages.ChannelMessage(cls, parse_channel(channel)).fill(2.5, 7_000_000_123, "base_link")
    ref = cls()
    if name == "twist":
        ref.linear.x = 2.5
    elif name == "odometry":
        ref.twist.twist.linear.x = 2.5
    elif name == "multiarray":
        ref.data = [0.0, 2.5]
    else:
        ref.linear_acceleration.y = 2.5
    if hasattr(ref, "header"):
        ref.header.stamp.sec, ref.header.stamp.nanosec, ref.header.frame_id = 7, 123, "base_link"
    assert type(out) is cls and out == ref


def test_types_come_from_topic_types_then_found_then_only_a_fitting_demo_guess():
    from kf_estimator.nodes import messages

    cmd, data1 = parse_channel("/cmd_vel:linear.x"), parse_channel("/w:data[1]")
    with pytest.raises(MessageTypeError, match=r"no type known for topic /cmd_vel.*give it in topic_types as "
                                               r"'/cmd_vel:pkg/msg/Type'"):
        messages.resolve_types([cmd], {})
    with pytest.raises(MessageTypeError, match="no type known for topic /w"):   # not std_msgs/Float64's 'data'
        messages.resolve_types([data1], {})
    assert messages.resolve_types([cmd], messages.parse_topic_types(["/cmd_vel:geometry_msgs/Twist"])) == {
        "/cmd_vel": "geometry_msgs/msg/Twist"}
    assert messages.resolve_types([cmd], {"/cmd_vel": "geometry_msgs/msg/Twist"},
                                  found={"/cmd_vel": "nav_msgs/msg/Odometry"}) == {
        "/cmd_vel": "geometry_msgs/msg/Twist"}
    assert messages.resolve_types([parse_channel("/j:velocity[0]")], {}) == {"/j": "sensor_msgs/msg/JointState"}
    with pytest.raises(ChannelError, match="has no field 'linear'"):
        messages.resolve_types([cmd], {}, found={"/cmd_vel": "nav_msgs/msg/Odometry"})
    with pytest.raises(ChannelError, match="'@world' needs an orientation quaternion"):
        messages.check_field(messages.message_class("geometry_msgs/msg/Twist"), parse_channel("/c:linear.x@world"))
    assert "no header, stamped by the node clock's time of arrival" in messages.stamp_source(
        "/cmd_vel", "geometry_msgs/msg/Twist")
    assert "stamped by header.stamp" in messages.stamp_source("/odom", "nav_msgs/msg/Odometry")


def test_installed_definitions_extend_an_empty_store():
    """A type rosbags' store lacks is read from the installed package's .msg (ament index)."""
    from rosbags.typesys import Stores, get_typestore

    catalog = TypeCatalog(get_typestore(Stores.EMPTY))
    assert catalog.ensure("nav_msgs/Odometry") == "nav_msgs/msg/Odometry"
    assert catalog.check_path("nav_msgs/msg/Odometry", parse_channel("/o:twist.covariance[35]")) == "float64"
    assert TypeCatalog(get_typestore(Stores.EMPTY), installed=False).knows("nav_msgs/msg/Odometry") is False


# -- no module named in a file is imported ---------------------------------------------------------
def test_a_type_named_this_does_not_import_the_module_this(tmp_path):
    """``this/msg/Foo`` (the Python module ``this`` prints on import): import_type refuses it, and
    bag_player skips its topic with one warning, plays the rest, and never imports ``this``."""
    bag = tmp_path / "this_bag"
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.LATEST)
    store.register(get_types_from_msg("float64 x\n", "this/msg/Foo"))
    with Writer(bag, version=8) as w:
        foo = w.add_connection("/foo", "this/msg/Foo", typestore=store)
        cmd = w.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=store)
        V3 = store.types["geometry_msgs/msg/Vector3"]
        for k in range(5):
            foo_msg = store.types["this/msg/Foo"](x=float(k))
            w.write(foo, 10**9 + k * 10**7, store.serialize_cdr(foo_msg, "this/msg/Foo"))
            twist = store.types["geometry_msgs/msg/Twist"](linear=V3(x=float(k), y=0.0, z=0.0),
                                                           angular=V3(x=0.0, y=0.0, z=0.0))
            w.write(cmd, 10**9 + k * 10**7, store.serialize_cdr(twist, "geometry_msgs/msg/Twist"))
    code = ("import sys\n"
            "from kf_estimator.nodes.messages import MessageTypeError, import_type\n"
            "try:\n    import_type('this/msg/Foo')\nexcept MessageTypeError as e:\n    print('refused:', e)\n"
            "from kf_estimator.tools import bag_player\n"
            f"rc = bag_player.main([{str(bag)!r}, '--rate', '50', '--no-wait'])\n"
            "print('rc', rc, 'imported this:', 'this' in sys.modules)\n")
    proc = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=60)
    text = proc.stdout + proc.stderr
    assert "rc 0 imported this: False" in proc.stdout, text
    assert "refused: message type 'this/msg/Foo' is not installed" in proc.stdout, text
    assert "Beautiful is better than ugly" not in text
    assert proc.stderr.count("topic /foo skipped") == 1, text
    assert "bag_player:   /cmd_vel: 5" in proc.stdout and "/foo:" not in proc.stdout, text


# -- bag_player on a ROS 1 bag -------------------------------------------------------------------
def _subscribe_all(ctx: object, executor: object):
    """A node with reliable keep-all subscriptions of the robot topics; returns (node, received lists)."""
    import rclpy
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    node = rclpy.create_node("robot_listener", context=ctx)
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    got: dict[str, list] = {t: [] for t in TYPES}
    for topic, cls in (("/cmd_vel", Twist), ("/odom", Odometry), ("/wheels", Float64MultiArray)):
        node.create_subscription(cls, topic, got[topic].append, qos)
    executor.add_node(node)
    return node, got


@pytest.mark.parametrize("rate", ["0", "20"])
def test_player_plays_a_ros1_bag_as_ros2_messages(robot, ros_context, executor, rate):
    """Every message of the ROS 1 bag arrives as its ROS 2 type with the recorded values and stamps:
    at rate 0 (lossless, -w 1) and at rate 20 with the default wait for subscribers."""
    from conftest import spin_until, to_ns

    folder, truth = robot
    node, got = _subscribe_all(ros_context, executor)
    extra = ["-w", "1"] if rate == "0" else []
    proc = subprocess.Popen([PY, "-m", "kf_estimator.tools.bag_player", str(folder / "robot.bag"), "--rate", rate,
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        K = len(truth.u)
        spin_until(executor, lambda: all(len(v) == K for v in got.values()) or proc.poll() is not None, 60)
        spin_until(executor, lambda: all(len(v) == K for v in got.values()), 5)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        node.destroy_node()
    assert proc.returncode == 0, out + err
    assert re.search(r"subscribers when playback starts: /cmd_vel: 1, /odom: 1, /wheels: 1", out), out + err
    assert {t: len(v) for t, v in got.items()} == {t: K for t in TYPES}, out + err
    np.testing.assert_array_equal([m.linear.x for m in got["/cmd_vel"]], truth.u)
    np.testing.assert_array_equal([m.twist.twist.linear.x for m in got["/odom"]], truth.v)
    np.testing.assert_array_equal([to_ns(m.header.stamp) for m in got["/odom"]], truth.t_ns)
    np.testing.assert_allclose([m.twist.covariance[35] for m in got["/odom"]], 0.01 * np.arange(1, K + 1))
    assert got["/odom"][0].header.frame_id == "odom" and got["/odom"][0].child_frame_id == "base_link"
    np.testing.assert_array_equal([list(m.data) for m in got["/wheels"]], np.c_[truth.u, truth.v, -truth.v])


def test_player_started_before_its_subscriber_waits_for_it(robot, ros_context, executor):
    """A player started 1.5 s before the subscriber exists loses nothing: by default it waits (up to
    --subscriber-wait s) for a matched subscriber and says how many each topic had at the start."""
    import rclpy
    from conftest import spin_for, spin_until
    from geometry_msgs.msg import Twist
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    folder, truth = robot
    proc = subprocess.Popen([PY, "-m", "kf_estimator.tools.bag_player", str(folder / "r2"), "--rate", "10",
                             "--topics", "/cmd_vel"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    node = None
    try:
        spin_for(executor, 1.5)
        node = rclpy.create_node("late_listener", context=ros_context)
        got: list = []
        node.create_subscription(Twist, "/cmd_vel", got.append,
                                 QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
        executor.add_node(node)
        spin_until(executor, lambda: len(got) == len(truth.u) or proc.poll() is not None, 60)
        spin_until(executor, lambda: len(got) == len(truth.u), 5)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        if node is not None:
            node.destroy_node()
    assert proc.returncode == 0 and "subscribers when playback starts: /cmd_vel: 1" in out, out + err
    np.testing.assert_array_equal([m.linear.x for m in got], truth.u)


def test_graph_types_are_the_publishers_advertised_types(ros_context, executor):
    import rclpy
    from conftest import spin_until
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from std_msgs.msg import Float64

    from kf_estimator.nodes import messages

    talker = rclpy.create_node("graph_talker", context=ros_context)
    looker = rclpy.create_node("graph_looker", context=ros_context)
    try:
        talker.create_publisher(Odometry, "/odom", 10)
        talker.create_publisher(Twist, "/cmd_vel", 10)
        talker.create_subscription(Float64, "/sub_only", lambda _m: None, 10)   # a subscription names no type
        topics = ["/odom", "/cmd_vel", "/sub_only", "/absent"]
        executor.add_node(looker)
        assert spin_until(executor, lambda: len(messages.graph_types(looker, topics)) == 2, 10)
        assert messages.graph_types(looker, topics) == {"/odom": "nav_msgs/msg/Odometry",
                                                        "/cmd_vel": "geometry_msgs/msg/Twist"}
        other = Context()   # a second participant: one refuses a second type on a topic it has
        rclpy.init(context=other)
        try:
            third = rclpy.create_node("graph_other", context=other)
            third.create_publisher(Float64, "/odom", 10)
            assert spin_until(executor, lambda: len(looker.get_publishers_info_by_topic("/odom")) == 2, 10)
            with pytest.raises(MessageTypeError, match=r"topic /odom: publishers advertise several types "
                                                       r"\(nav_msgs/msg/Odometry, std_msgs/msg/Float64\)"):
                messages.graph_types(looker, topics)
        finally:
            rclpy.shutdown(context=other)
    finally:
        talker.destroy_node()
        looker.destroy_node()
