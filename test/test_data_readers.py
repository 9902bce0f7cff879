"""CSV and rosbag2 readers (bags written here with rosbags' Writer, sqlite3 and mcap) and preprocessing."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from kf_estimator.data import ChannelError, IOData
from kf_estimator.data.bag_reader import list_topics, read_bag, read_series
from kf_estimator.data.csv_reader import read_csv
from kf_estimator.data.errors import DataError
from kf_estimator.data.preprocess import check_excitation, check_finite, decimate, detrend, excitation_order

TS = get_typestore(Stores.LATEST)
T = TS.types
PLUGINS = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}


# -- CSV -------------------------------------------------------------------------------------
def _csv(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "rec.csv"
    path.write_text(text)
    return path


def test_csv_reads_columns_in_given_order(tmp_path):
    path = _csv(tmp_path, "time,a,b,c\n0.0,1,2,3\n0.5,4,5,6\n1.0,7,8,9\n")
    d = read_csv(path, inputs=["c", "a"], outputs=["b"], time_column="time")
    assert d.Ts == pytest.approx(0.5)
    np.testing.assert_array_equal(d.u, [[3, 1], [6, 4], [9, 7]])
    np.testing.assert_array_equal(d.y[:, 0], [2, 5, 8])
    assert d.input_names == ["c", "a"] and d.output_names == ["b"]
    d2 = read_csv(path, inputs=["a"], outputs=["b"], ts=0.1)
    assert d2.Ts == 0.1 and d2.N == 3


def test_csv_missing_column_lists_existing(tmp_path):
    path = _csv(tmp_path, "torque,acceleration\n1,2\n3,4\n")
    with pytest.raises(DataError) as err:
        read_csv(path, inputs=["force"], outputs=["acceleration"], ts=1.0)
    msg = str(err.value)
    assert "'force'" in msg and "torque" in msg and "acceleration" in msg


def test_csv_needs_sample_time_and_uniform_time(tmp_path):
    path = _csv(tmp_path, "t,u,y\n0,1,2\n1,3,4\n2.5,5,6\n")
    with pytest.raises(DataError, match="sample time is unknown"):
        read_csv(path, ["u"], ["y"])
    with pytest.raises(DataError, match="not uniformly sampled"):
        read_csv(path, ["u"], ["y"], time_column="t")
    bad = _csv(tmp_path, "u,y\n1,2\n1,x\n")
    with pytest.raises(DataError, match=r"line 3, column 'y'.*'x'"):
        read_csv(bad, ["u"], ["y"], ts=1.0)



def _csv_bytes(tmp_path: Path, data: bytes) -> Path:
    path = tmp_path / "rec.csv"
    path.write_bytes(data)
    return path


def test_csv_with_a_utf8_bom_finds_its_first_column(tmp_path):
    path = _csv_bytes(tmp_path, "u,y\n1,2\n3,4\n".encode("utf-8-sig"))
    d = read_csv(path, ["u"], ["y"], ts=0.1)
    np.testing.assert_array_equal(d.u[:, 0], [1, 3])


def test_csv_duplicate_column_names_are_refused_naming_them(tmp_path):
    path = _csv(tmp_path, "u,y,u,y,z\n1,2,3,4,5\n")
    with pytest.raises(DataError, match=r"the header names columns 'u', 'y' more than once \(columns: u, y, u, y, z\)"):
        read_csv(path, ["u"], ["z"], ts=0.1)


@pytest.mark.parametrize("inputs,outputs,words", [
    (["u"], ["u"], "channel 'u' is given as both an input and an output"),
    (["u", "y"], ["y"], "channel 'y' is given as both"),
    (["u", "u"], ["y"], "input channel 'u' is given more than once"),
    (["u"], [" y", "y"], "output channel 'y' is given more than once"),
])
def test_csv_the_same_column_twice_is_refused(tmp_path, inputs, outputs, words):
    path = _csv(tmp_path, "u,y\n1,2\n3,4\n")
    with pytest.raises(DataError, match=words):
        read_csv(path, inputs, outputs, ts=0.1)


@pytest.mark.parametrize("data,words", [
    (b"u,y\n1,2\n3," + b"4" * 200_000 + b"\n", r"line 3: field larger than field limit \(131072\)"),
    (b"u,y\n1,2\n3,\xff\n", r"not UTF-8 text \(byte 0xff on line 3\)"),
    (b"u,y\n" + b"1,2\n" * 1000 + b"\xc3(", r"not UTF-8 text \(byte 0xc3 on line 1002\)"),
    (b"u,y\n" + b"1" * (3 * 2**20), r"line 2 is longer than 1048576 characters"),
], ids=["200kB-field", "non-utf8", "non-utf8-late", "no-line-break"])
def test_csv_beyond_the_bounds_is_one_data_error(tmp_path, data, words):
    path = _csv_bytes(tmp_path, data)
    with pytest.raises(DataError, match=words) as err:
        read_csv(path, ["u"], ["y"], ts=0.1)
    assert "\n" not in str(err.value) and len(str(err.value)) < 300


def test_csv_over_the_size_bound_is_refused_without_reading(tmp_path):
    from kf_estimator.data.csv_reader import MAX_CSV_BYTES

    path = tmp_path / "sparse.csv"
    with path.open("wb") as fh:
        fh.truncate(2 * 2**30)            # 2 GiB of NUL bytes, sparse: no disk, no line break
    with pytest.raises(DataError, match=rf"2147483648 bytes, over the bound of {MAX_CSV_BYTES} bytes"):
        read_csv(path, ["u"], ["y"], ts=0.1)


def test_csv_huge_header_is_listed_bounded(tmp_path):
    path = _csv(tmp_path, ",".join(f"column_{i}" for i in range(5000)) + "\n" + ",".join(["1"] * 5000) + "\n")
    with pytest.raises(DataError, match=r"no column 'u' \(columns: column_0, .*\.\.\. \(5000 columns\)\)") as err:
        read_csv(path, ["u"], ["column_1"], ts=0.1)
    assert len(str(err.value)) < 600


def test_csv_empty_cell_is_nan_and_check_finite_names_rows(tmp_path):
    path = _csv(tmp_path, "u,y\n1,2\n,4\n5,6\n")
    d = read_csv(path, ["u"], ["y"], ts=1.0)
    assert np.isnan(d.u[1, 0])
    with pytest.raises(DataError, match=r"1 of 3 samples hold NaN.*rows 1;.*channels u"):
        check_finite(d)


# -- bags ------------------------------------------------------------------------------------
def _header(t: float):
    sec = int(np.floor(t))
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9))),
                                    frame_id="base")


def _write(conn, writer, msg, t_recv: float) -> None:
    writer.write(conn, int(round(t_recv * 1e9)), TS.serialize_cdr(msg, msg.__msgtype__))


def make_bag(folder: Path, plugin: str, *, n: int = 200, ts: float = 0.01, seed: int = 0,
             jitter: float = 0.0, empty_topic: bool = False) -> dict:
    """A bag with joint_states (output), motor_torque (input), imu and an unstamped command.

    Returns the truth: stamps and values written per topic.
    """
    rng = np.random.default_rng(seed)
    t0 = 100.0
    t_out = t0 + ts * np.arange(n) + jitter * ts * rng.uniform(-1, 1, n)
    t_in = t0 + ts * np.arange(n) + jitter * ts * rng.uniform(-1, 1, n)
    t_in[0] = min(t_in[0], t_out[0])
    vel = np.sin(2 * np.pi * 0.7 * (t_out - t0))
    torque = rng.standard_normal(n)
    quats = Rotation.random(n, random_state=seed).as_quat()
    acc_body = rng.standard_normal((n, 3))
    truth = {"t_out": t_out, "vel": vel, "t_in": t_in, "torque": torque, "quats": quats, "acc_body": acc_body}
    with Writer(folder, version=9, storage_plugin=PLUGINS[plugin]) as w:
        cj = w.add_connection("/robot_arm/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
        cw = w.add_connection("/robot_arm/motor_torque", "geometry_msgs/msg/WrenchStamped", typestore=TS)
        ci = w.add_connection("/uav/imu", "sensor_msgs/msg/Imu", typestore=TS)
        cc = w.add_connection("/cmd", "std_msgs/msg/Float64", typestore=TS)
        if empty_topic:
            w.add_connection("/quiet", "std_msgs/msg/Float64", typestore=TS)
        V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        for k in range(n):
            recv = t0 + ts * k + 0.003  # receive time: a fixed latency after the nominal stamp
            _write(cj, w, T["sensor_msgs/msg/JointState"](
                header=_header(t_out[k]), name=["j1", "j2"], position=np.array([0.0, 1.0]),
                velocity=np.array([vel[k], -vel[k]]), effort=np.zeros(2)), recv)
            _write(cw, w, T["geometry_msgs/msg/WrenchStamped"](
                header=_header(t_in[k]), wrench=T["geometry_msgs/msg/Wrench"](
                    force=V3(x=0.0, y=0.0, z=0.0), torque=V3(x=0.0, y=0.0, z=torque[k]))), recv)
            q = quats[k]
            _write(ci, w, T["sensor_msgs/msg/Imu"](
                header=_header(t0 + ts * k), orientation=Q(x=q[0], y=q[1], z=q[2], w=q[3]),
                orientation_covariance=np.zeros(9), angular_velocity=V3(x=0.0, y=0.0, z=0.0),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=V3(x=acc_body[k, 0], y=acc_body[k, 1], z=acc_body[k, 2]),
                linear_acceleration_covariance=np.zeros(9)), recv)
            _write(cc, w, T["std_msgs/msg/Float64"](data=float(k)), recv)
    return truth


@pytest.fixture(params=sorted(PLUGINS))
def bag(request, tmp_path):
    folder = tmp_path / f"bag_{request.param}"
    truth = make_bag(folder, request.param)
    return folder, truth


def test_bag_lists_topics(bag):
    folder, _ = bag
    topics = {t.name: (t.msgtype, t.count) for t in list_topics(folder)}
    assert topics["/robot_arm/joint_states"] == ("sensor_msgs/msg/JointState", 200)
    assert topics["/cmd"] == ("std_msgs/msg/Float64", 200)


def test_bag_reads_channels_and_units(bag):
    folder, truth = bag
    d = read_bag(folder, inputs=["/robot_arm/motor_torque:wrench.torque.z"],
                 outputs=["/robot_arm/joint_states:velocity[1]"])
    assert d.Ts == pytest.approx(0.01, rel=1e-9)
    assert d.N == 200 and d.t0 == pytest.approx(100.0, abs=1e-9)
    np.testing.assert_allclose(d.u[:, 0], truth["torque"], atol=1e-12)
    np.testing.assert_allclose(d.y[:, 0], -truth["vel"], atol=1e-9)
    assert d.input_names == ["motor_torque_wrench_torque_z"] and d.output_names == ["joint_states_velocity_1"]
    assert d.input_units == ["N m"] and d.output_units == ["rad/s"]
    # a .db3 / .mcap file path means its folder
    inner = next(p for p in folder.iterdir() if p.suffix in (".db3", ".mcap"))
    assert read_bag(inner, [], ["/robot_arm/joint_states:velocity[0]"]).N == 200


def test_bag_imu_world_rotation_matches_scipy(bag):
    folder, truth = bag
    series = read_series(folder, ["/uav/imu:linear_acceleration.y@world", "/uav/imu:linear_acceleration.y"])
    expected = Rotation.from_quat(truth["quats"]).apply(truth["acc_body"])[:, 1]
    np.testing.assert_allclose(series[0].values, expected, atol=1e-12)
    np.testing.assert_allclose(series[1].values, truth["acc_body"][:, 1], atol=1e-15)
    assert not np.allclose(series[0].values, series[1].values)


def test_world_rotation_equals_scipy_for_any_quaternion_scale():
    """The closed-form body -> world rotation against scipy's Rotation (which normalises too), on
    random quaternions scaled by 1e-6 .. 1e6 and random vectors; bad quaternions are named."""
    from types import SimpleNamespace

    from kf_estimator.data.channels import rotate_to_world

    rng = np.random.default_rng(4)
    quats = Rotation.random(500, random_state=5).as_quat() * 10.0 ** rng.uniform(-6, 6, (500, 1))
    vecs = rng.standard_normal((500, 3)) * 10.0
    got = np.array([rotate_to_world(SimpleNamespace(x=q[0], y=q[1], z=q[2], w=q[3]), tuple(v))
                    for q, v in zip(quats, vecs)])
    np.testing.assert_allclose(got, Rotation.from_quat(quats).apply(vecs), rtol=0, atol=1e-12)
    for bad in ((0.0, 0.0, 0.0, 0.0), (float("nan"), 0.0, 0.0, 1.0), (float("inf"), 0.0, 0.0, 1.0)):
        with pytest.raises(ChannelError, match="is not a finite non-zero quaternion"):
            rotate_to_world(SimpleNamespace(x=bad[0], y=bad[1], z=bad[2], w=bad[3]), (1.0, 0.0, 0.0))


def test_bag_unstamped_messages_use_receive_time(bag):
    folder, _ = bag
    (s,) = read_series(folder, ["/cmd:data"])
    assert s.stamp_source == "receive time"
    np.testing.assert_allclose(s.t_ns * 1e-9, 100.0 + 0.01 * np.arange(200) + 0.003, atol=1e-9)
    (j,) = read_series(folder, ["/robot_arm/joint_states:velocity[0]"])
    assert j.stamp_source == "header"


@pytest.mark.parametrize("plugin", sorted(PLUGINS))
def test_bag_alignment_with_jittered_stamps(tmp_path, plugin):
    folder = tmp_path / "jitter"
    truth = make_bag(folder, plugin, n=300, ts=0.01, seed=3, jitter=0.3)
    d = read_bag(folder, inputs=["/robot_arm/motor_torque:wrench.torque.z"],
                 outputs=["/robot_arm/joint_states:velocity[0]"])
    # default Ts: the median spacing of the output stamps
    assert d.Ts == pytest.approx(float(np.median(np.diff(truth["t_out"]))), rel=1e-6)
    grid = d.t
    assert grid[0] >= max(truth["t_out"][0], truth["t_in"][0]) - 1e-9
    assert grid[-1] <= min(truth["t_out"][-1], truth["t_in"][-1]) + 1e-9
    # outputs: interpolated values of the continuous signal; error <= Ts_max^2/8 * max|y''|
    w = 2 * np.pi * 0.7
    gap = np.max(np.diff(truth["t_out"]))
    np.testing.assert_allclose(d.y[:, 0], np.sin(w * (grid - 100.0)), atol=gap ** 2 / 8 * w ** 2 + 1e-9)
    # inputs: zero-order hold -- the last command stamped at or before each grid time
    expected_u = [truth["torque"][np.flatnonzero(truth["t_in"] <= tg + 1e-9)[-1]] for tg in grid]
    np.testing.assert_array_equal(d.u[:, 0], expected_u)


def test_bag_unknown_topic_and_field_list_what_exists(bag):
    folder, _ = bag
    with pytest.raises(DataError) as err:
        read_bag(folder, ["/robot_arm/torque:data"], ["/robot_arm/joint_states:velocity[0]"])
    assert "no topic '/robot_arm/torque'" in str(err.value) and "/robot_arm/motor_torque" in str(err.value)
    with pytest.raises(ChannelError) as err:
        read_bag(folder, [], ["/robot_arm/joint_states:speed[0]"])
    assert "no field 'speed'" in str(err.value) and "velocity" in str(err.value)
    with pytest.raises(ChannelError, match=r"index \[5\] out of range \(2 elements\)"):
        read_bag(folder, [], ["/robot_arm/joint_states:velocity[5]"])



def test_bag_the_same_channel_as_input_and_output_is_refused(bag):
    folder, _ = bag
    with pytest.raises(DataError, match=r"channel '/robot_arm/joint_states:velocity\[0\]' is given as both"):
        read_bag(folder, ["/robot_arm/joint_states:velocity[0]"], ["/robot_arm/joint_states:velocity[0]"])


@pytest.mark.parametrize("plugin", sorted(PLUGINS))
def test_bag_empty_topic(tmp_path, plugin):
    folder = tmp_path / "e"
    make_bag(folder, plugin, n=20, empty_topic=True)
    with pytest.raises(DataError, match="topic '/quiet' has no messages"):
        read_bag(folder, ["/quiet:data"], ["/robot_arm/joint_states:velocity[0]"])


@pytest.mark.parametrize("plugin", sorted(PLUGINS))
def test_bag_truncated_file(tmp_path, plugin):
    folder = tmp_path / "t"
    make_bag(folder, plugin, n=100)
    inner = next(p for p in folder.iterdir() if p.suffix in (".db3", ".mcap"))
    data = inner.read_bytes()
    inner.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"bag '.*': cannot be opened"):
        read_bag(folder, [], ["/robot_arm/joint_states:velocity[0]"])


def test_bag_missing_metadata(tmp_path):
    folder = tmp_path / "m"
    make_bag(folder, "sqlite3", n=10)
    (folder / "metadata.yaml").unlink()
    with pytest.raises(DataError, match=r"missing metadata.yaml.*found: m.db3"):
        list_topics(folder)
    with pytest.raises(DataError, match="no such file or folder"):
        list_topics(tmp_path / "nowhere")


def test_bag_output_gap_refused(tmp_path):
    folder = tmp_path / "g"
    truth = make_bag(folder, "mcap", n=50)
    cut = tmp_path / "gap"
    with Writer(cut, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/p", "geometry_msgs/msg/PointStamped", typestore=TS)
        for k, t in enumerate(truth["t_out"]):
            if 20 <= k < 30:
                continue
            msg = T["geometry_msgs/msg/PointStamped"](header=_header(t), point=T["geometry_msgs/msg/Point"](
                x=0.0, y=float(k), z=0.0))
            _write(c, w, msg, t)
    with pytest.raises(DataError, match=r"output '/p:point.y' has a gap of 0.11 s"):
        read_bag(cut, [], ["/p:point.y"])


# -- preprocessing ---------------------------------------------------------------------------
def test_decimate_removes_aliasing_component():
    Ts, R = 0.001, 10
    t = Ts * np.arange(5000)
    low = np.sin(2 * np.pi * 3.0 * t)
    high = np.sin(2 * np.pi * 170.0 * t)  # above the new Nyquist (50 Hz): would alias to 30 Hz
    d = IOData(u=(low + high)[:, None], y=(2 * low + high)[:, None], Ts=Ts, name="d")
    dd = decimate(d, R)
    assert dd.Ts == pytest.approx(0.01) and dd.N == 500 and dd.meta["decimated_by"] == 10
    inner = slice(20, -20)  # away from the filter's edge transients
    np.testing.assert_allclose(dd.u[inner, 0], low[::R][inner], atol=0.02)
    np.testing.assert_allclose(dd.y[inner, 0], 2 * low[::R][inner], atol=0.03)
    # plain down-sampling would keep the aliased 30 Hz component
    assert np.max(np.abs((low + high)[::R][inner] - low[::R][inner])) > 0.5
    with pytest.raises(DataError, match="integer >= 1"):
        decimate(d, 0)


def test_detrend_remembers_means():
    rng = np.random.default_rng(1)
    d = IOData(u=rng.standard_normal((100, 2)) + [3.0, -1.0], y=rng.standard_normal((100, 1)) + 7.0, Ts=1.0)
    dd = detrend(d)
    np.testing.assert_allclose(dd.u.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(dd.meta["input_offset"], d.u.mean(axis=0))
    np.testing.assert_allclose(dd.meta["output_offset"], d.y.mean(axis=0))
    np.testing.assert_allclose(dd.y + dd.meta["output_offset"], d.y)


def test_excitation_order_of_sums_of_sinusoids():
    t = np.arange(2000)
    one = np.sin(0.3 * t)
    three = one + np.sin(0.9 * t + 1) + np.sin(1.7 * t + 2)
    assert excitation_order(one, 12) == 2
    assert excitation_order(three, 12) == 6
    assert excitation_order(np.random.default_rng(0).standard_normal(2000), 12) == 12
    d = IOData(u=np.full((200, 1), 2.0), y=np.zeros((200, 1)), Ts=1.0, input_names=["torque"], name="d")
    with pytest.raises(DataError, match="input 'torque' is constant"):
        check_excitation(d, 4)
    d2 = IOData(u=one[:, None], y=np.zeros((2000, 1)), Ts=1.0, input_names=["torque"], name="d")
    with pytest.raises(DataError, match="order 2 only"):
        check_excitation(d2, 4)


def test_package_exports_the_readers():
    import kf_estimator.data as data
    from kf_estimator.data import bag_reader, csv_reader, errors
    assert data.read_csv is csv_reader.read_csv and data.read_bag is bag_reader.read_bag
    assert data.list_topics is bag_reader.list_topics and data.DataError is errors.DataError
    assert {"read_csv", "read_bag", "list_topics", "DataError"} <= set(data.__all__)


def test_bag_metadata_with_an_alias_bomb_is_refused_before_rosbags_reads_it(bag, tmp_path):
    """The bag metadata is read with the bounded loader before rosbags (whose YAML reader expands aliases)."""
    import shutil

    import yaml

    folder = tmp_path / "bomb"
    shutil.copytree(bag[0], folder)
    meta = folder / "metadata.yaml"
    doc = yaml.safe_load(meta.read_text())
    first = doc["rosbag2_bagfile_information"].pop("topics_with_message_count")[0]
    levels = [f"  x0: &a0 [{yaml.safe_dump(first, default_flow_style=True, width=10**6).strip()}]"]
    levels += [f"  x{i + 1}: &a{i + 1} [{', '.join([f'*a{i}'] * 9)}]" for i in range(8)]
    meta.write_text(yaml.safe_dump(doc) + "\n".join(levels) + "\n  topics_with_message_count: *a8\n")
    with pytest.raises(DataError, match=r"^bag '.*bomb': metadata .*metadata.yaml: line \d+, column 7: anchor '&a0'"):
        read_bag(folder, [], ["/robot_arm/joint_states:velocity[0]"])
