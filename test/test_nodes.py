"""The estimator nodes in-process on real rclpy (own Context per test), against the offline core.

Oracle: :func:`kf_estimator.estimators.multirate.run` on the same samples with the estimator
the factory builds; the node must publish the same numbers (1e-12) and account for every message.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import LINSYS2, REPO, Harness, simulate_linsys2, spin_for, spin_until

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.estimators.multirate import run
from kf_estimator.identification.metrics import fit_percent
from kf_estimator.nodes.ekf_node import EKFNode
from kf_estimator.nodes.kalman_node import KalmanNode
from kf_estimator.nodes.params import ParameterError
from kf_estimator.nodes.pf_node import PFNode
from kf_estimator.nodes.ukf_node import UKFNode

MODEL = LINSYS2  # the model the Harness runs (the known-truth data come from it)
VALIDATION = REPO / "bags/robot_arm_validation"
T0_NS = 100_000_000_000
TS_NS = 5_000_000


def stamps(n: int, t0: int = T0_NS) -> list[int]:
    return [t0 + k * TS_NS for k in range(n)]


def core(kind: str, u: np.ndarray, y: np.ndarray, every: int = 1, horizon: int = 0, **options: object):
    from kf_estimator.model.model_file import load_model

    return run(build_estimator(kind, load_model(MODEL), **options), u, y, correction_every=every, horizon=horizon)


def check_against_core(h: Harness, tr, n: int, t0: int = T0_NS) -> None:
    """Predictions, innovations, std and NIS of the node == the core's trace (1e-12)."""
    assert [t for t, _ in h.out["predicted"]] == stamps(n, t0)
    np.testing.assert_allclose(h.values("predicted"), tr.y_pred[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(h.values("std"), np.sqrt(tr.S[:, 0, 0]), rtol=0, atol=1e-12)
    corrected = np.flatnonzero(tr.corrected & np.isfinite(tr.innovation[:, 0]))
    assert [t for t, _ in h.out["innovation"]] == [stamps(n, t0)[k] for k in corrected]
    np.testing.assert_allclose(h.values("innovation"), tr.innovation[corrected, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(h.out["nis"], tr.nis[tr.corrected], rtol=1e-12, atol=1e-12)


def accounted(h: Harness, sent: int) -> None:
    c = h.node.counters
    assert c.received == sent
    assert c.processed + c.late + c.rejected_total + len(h.node.buffer) == sent


def test_default_parameters_run_the_robot_arm_model(ros_context, executor):
    """No parameters at all: the robot-arm demo model (identified from bags/robot_arm_estimation) on the
    robot-arm topics, sensor-data QoS."""
    from kf_estimator.nodes.kalman_node import KalmanNode as K

    node = K(context=ros_context)
    try:
        assert node.model.name == "robot_arm_demo" and node.model.Ts == 0.005
        assert [c.text for c in node.input_channels] == ["/robot_arm/motor_torque:wrench.torque.z"]
        assert [c.text for c in node.output_channels] == ["/robot_arm/joint_states:velocity[0]"]
        topics = dict(node.get_publisher_names_and_types_by_node(node.get_name(), node.get_namespace()))
        assert topics["/kalman_node/predicted/joint_states_velocity_0"] == ["sensor_msgs/msg/JointState"]
        assert topics["/kalman_node/innovation/joint_states_velocity_0"] == ["sensor_msgs/msg/JointState"]
        assert topics["/kalman_node/state"] == ["std_msgs/msg/Float64MultiArray"]
        subs = dict(node.get_subscriber_names_and_types_by_node(node.get_name(), node.get_namespace()))
        assert subs["/robot_arm/motor_torque"] == ["geometry_msgs/msg/WrenchStamped"]
        assert subs["/robot_arm/joint_states"] == ["sensor_msgs/msg/JointState"]
    finally:
        node.destroy_node()


def test_kalman_one_step_equals_the_core_and_counts_every_message(ros_context, executor):
    u, y, _ = simulate_linsys2(400, seed=1)
    h = Harness(ros_context, executor, KalmanNode, horizon=10)
    h.send(u, y)
    h.wait_predicted(400)
    spin_for(executor, 0.1)
    tr = core("kalman", u, y, horizon=10)
    check_against_core(h, tr, 400)
    node_fit = fit_percent(y[:, 0], h.values("predicted"))[0]
    core_fit = fit_percent(y[:, 0], tr.y_pred[:, 0])[0]
    assert abs(node_fit - core_fit) < 1e-9 and node_fit > 50.0
    # horizon: y(k+10|k) stamped t_{k+10}
    assert [t for t, _ in h.out["forecast"]] == [s + 10 * TS_NS for s in stamps(400)]
    np.testing.assert_allclose(h.values("forecast"), tr.forecast[:, -1, 0], rtol=0, atol=1e-12)
    accounted(h, 800)
    assert h.node.counters.processed == 800 and h.node.counters.late == 0
    assert spin_until(executor, lambda: h.diagnostics.get("processed") == "800", 5.0)
    d = h.diagnostics
    assert d["received"] == "800" and d["rejected"] == "0" and d["late"] == "0" and d["corrections"] == "400"
    low, high, mean = float(d["nis_band_low"]), float(d["nis_band_high"]), float(d["nis_mean"])
    assert low < 1.0 < high and np.isfinite(mean) and float(d["compute_time_mean_us"]) > 0


@pytest.mark.skipif(not VALIDATION.exists(), reason="demo bag bags/robot_arm_validation not generated")
def test_correction_every_10_gives_the_core_10_step_predictions(ros_context, executor):
    """The seed's multi-rate case on the first 3 s of the validation demo bag's samples."""
    from kf_estimator.data.bag_reader import read_bag

    data = read_bag(VALIDATION, ["/robot_arm/motor_torque:wrench.torque.z"], ["/robot_arm/joint_states:velocity[0]"])
    u, y = data.u[:600], data.y[:600]
    h = Harness(ros_context, executor, KalmanNode, correction_every=10)
    h.send(u, y, t0=data.t0)
    h.wait_predicted(600)
    spin_for(executor, 0.1)
    tr = core("kalman", u, y, every=10)
    t0 = int(round(data.t0 * 1e9))
    check_against_core(h, tr, 600, t0=t0)
    assert len(h.out["innovation"]) == 60
    # the prediction just before each correction is the 10-step-ahead one
    assert set(tr.steps_ahead[10::10]) == {10}
    assert abs(fit_percent(y[:, 0], h.values("predicted"))[0] - fit_percent(y[:, 0], tr.y_pred[:, 0])[0]) < 1e-9
    assert h.node.counters.unused_measurements == 540
    accounted(h, 1200)


@pytest.mark.parametrize("node_cls,kind,options", [
    (EKFNode, "ekf", {}),
    (UKFNode, "ukf", {"alpha": 0.5, "beta": 2.0, "kappa": 1.0}),
    (PFNode, "pf", {"particles": 200, "seed": 7}),
])
def test_other_nodes_equal_their_core_estimator(ros_context, executor, node_cls, kind, options):
    u, y, _ = simulate_linsys2(120, seed=3)
    h = Harness(ros_context, executor, node_cls, **options)
    h.send(u, y)
    h.wait_predicted(120)
    spin_for(executor, 0.1)
    check_against_core(h, core(kind, u, y, **options), 120)
    accounted(h, 240)


def test_shuffled_cross_topic_arrival_is_reordered(ros_context, executor):
    """Torque and joint messages arrive out of order (blocks of 4 steps, inside the 50 ms window)."""
    u, y, _ = simulate_linsys2(200, seed=4)
    rng = np.random.default_rng(0)
    order = []
    for start in range(0, 200, 4):
        block = [(i, k) for k in range(start, min(start + 4, 200)) for i in (0, 1)]
        order += [block[j] for j in rng.permutation(len(block))]
    assert order[:8] != [(i, k) for k in range(4) for i in (0, 1)]
    h = Harness(ros_context, executor, KalmanNode)
    h.send(u, y, order=order)
    h.wait_predicted(200)
    spin_for(executor, 0.1)
    check_against_core(h, core("kalman", u, y), 200)
    assert h.node.counters.late == 0
    accounted(h, 400)


@pytest.mark.parametrize("first", [0, 1], ids=["torque-first", "joints-first"])
def test_cross_topic_skew_beyond_the_window_loses_nothing(ros_context, executor, first):
    """One topic's whole stream (1 s of stamps, 20 x reorder_window) arrives before the other's:
    the per-topic watermark still gives exactly the core's steps, nothing late (was: all of the
    second topic late under a single newest-stamp watermark)."""
    u, y, _ = simulate_linsys2(200, seed=14)
    h = Harness(ros_context, executor, KalmanNode, flush_timeout=5.0)
    h.send(u, y, order=[(first, k) for k in range(200)])
    assert spin_until(executor, lambda: h.node.counters.received == 200, 10.0)   # all of one topic taken
    h.send(u, y, order=[(1 - first, k) for k in range(200)])
    h.wait_predicted(200)
    spin_for(executor, 0.1)
    check_against_core(h, core("kalman", u, y), 200)
    assert h.node.counters.late == 0
    accounted(h, 400)


def test_late_message_is_counted_not_used(ros_context, executor):
    u, y, _ = simulate_linsys2(100, seed=5)
    h = Harness(ros_context, executor, KalmanNode)
    h.send(u, y)
    h.wait_predicted(100)
    h.joints(T0_NS + 50 * TS_NS, 123.0)     # step 50 was processed long ago (0.25 s < jump threshold)
    assert spin_until(executor, lambda: h.node.counters.late == 1, 5.0)
    spin_for(executor, 0.3)
    assert h.node.counters.time_jumps == 0 and len(h.out["predicted"]) == 100
    check_against_core(h, core("kalman", u, y), 100)
    accounted(h, 201)


def test_backward_time_jump_resets_and_restarts_the_filter(ros_context, executor):
    u, y, _ = simulate_linsys2(160, seed=6)
    h = Harness(ros_context, executor, KalmanNode)
    h.send(u[:80], y[:80])
    h.wait_predicted(80)
    h.send(u[80:], y[80:], t0=95.0)          # the bag loops: stamps 5 s back (> 1 s threshold)
    h.wait_predicted(160)
    spin_for(executor, 0.1)
    c = h.node.counters
    assert c.time_jumps == 1 and c.resets == 1
    first, second = core("kalman", u[:80], y[:80]), core("kalman", u[80:], y[80:])
    np.testing.assert_allclose(h.values("predicted")[:80], first.y_pred[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(h.values("predicted")[80:], second.y_pred[:, 0], rtol=0, atol=1e-12)
    assert h.out["predicted"][80][0] == 95_000_000_000
    accounted(h, 320)


def test_nan_measurement_is_counted_and_the_node_keeps_publishing(ros_context, executor):
    u, y, _ = simulate_linsys2(120, seed=7)
    h = Harness(ros_context, executor, KalmanNode)
    y_bad = y.copy()
    y_bad[40, 0] = np.nan
    h.send(u, y_bad)
    h.joints(T0_NS + 119 * TS_NS, 0.0, velocity=[])     # missing field: velocity[0] absent
    h.wait_predicted(120)
    spin_for(executor, 0.1)
    c = h.node.counters
    assert c.rejected["non_finite"] == 1 and c.rejected["missing_field"] == 1
    check_against_core(h, core("kalman", u, y_bad), 120)   # the core skips the NaN entry the same way
    accounted(h, 241)


def test_mahalanobis_gate_skips_outliers_counts_them_and_equals_the_core(ros_context, executor):
    """mahalanobis_gate: 25 on the node = the offline runner with the same gate (1e-12); the
    outliers (40 innovation sigma) are gated and counted on /diagnostics, never corrected with."""
    from kf_estimator.estimators.guard import MahalanobisGate, NISGuard
    from kf_estimator.model.model_file import load_model

    u, y, _ = simulate_linsys2(300, seed=12)
    clean = core("kalman", u, y)
    y_bad = y.copy()
    hit = [60, 61, 150, 240]
    y_bad[hit, 0] += 40.0 * np.sqrt(clean.S[-1, 0, 0])
    est = build_estimator("kalman", load_model(MODEL))
    tr = run(est, u, y_bad, guard=NISGuard(), gate=MahalanobisGate(25.0))
    assert est.health.gated == len(hit)
    h = Harness(ros_context, executor, KalmanNode, mahalanobis_gate=25.0)
    h.send(u, y_bad)
    h.wait_predicted(300)
    spin_for(executor, 0.1)
    np.testing.assert_allclose(h.values("predicted"), tr.y_pred[:, 0], rtol=0, atol=1e-12)
    assert [t for t, _ in h.out["innovation"]] == [s for k, s in enumerate(stamps(300)) if k not in hit]
    h.node.publish_diagnostics()
    assert spin_until(executor, lambda: h.diagnostics.get("gated") == str(len(hit)), 5.0), h.diagnostics
    assert h.diagnostics["gate_resets"] == "0" and h.diagnostics["non_finite_measurements"] == "0"
    accounted(h, 600)


def test_sensor_timeout_predicts_only_and_is_reported(ros_context, executor):
    u, y, _ = simulate_linsys2(200, seed=8)
    h = Harness(ros_context, executor, KalmanNode, sensor_timeout=0.2)
    y_gap = y.copy()
    y_gap[50:, 0] = np.nan                              # joints stop after step 49
    order = [(0, k) for k in range(200)]
    order = sorted(order + [(1, k) for k in range(50)], key=lambda ik: (ik[1], ik[0]))
    h.send(u, y, order=order)
    h.wait_predicted(200)
    assert spin_until(executor, lambda: h.diagnostics.get("sensor_timeout") == "/robot_arm/joint_states", 5.0)
    tr = core("kalman", u, y_gap)
    np.testing.assert_allclose(h.values("predicted"), tr.y_pred[:, 0], rtol=0, atol=1e-12)
    assert len(h.out["innovation"]) == 50


def test_reset_service(ros_context, executor):
    from std_srvs.srv import Trigger

    u, y, _ = simulate_linsys2(60, seed=9)
    h = Harness(ros_context, executor, KalmanNode)
    h.send(u[:30], y[:30])
    h.wait_predicted(30)
    client = h.tester.create_client(Trigger, "/kalman_node/reset")
    assert spin_until(executor, client.service_is_ready, 5.0)
    future = client.call_async(Trigger.Request())
    assert spin_until(executor, future.done, 5.0) and future.result().success
    h.send(u[30:], y[30:], t0=100.0 + 30 * 0.005)
    h.wait_predicted(60)
    np.testing.assert_allclose(h.values("predicted")[30:], core("kalman", u[30:], y[30:]).y_pred[:, 0],
                               rtol=0, atol=1e-12)
    assert h.node.counters.resets == 1


def test_timer_mode_predicts_on_the_clock(ros_context, executor):
    h = Harness(ros_context, executor, KalmanNode, mode="timer", prediction_period=0.005)
    import time

    t_end = time.monotonic() + 0.5
    k = 0
    while time.monotonic() < t_end:
        now = h.node.get_clock().now().nanoseconds
        h.torque(now, 0.01)
        h.joints(now, 0.5)
        k += 1
        executor.spin_once(timeout_sec=0.01)
    assert spin_until(executor, lambda: h.node.counters.processed == 2 * k, 5.0)
    t = np.array([s for s, _ in h.out["predicted"]])
    assert len(t) >= 20 and np.all(np.diff(t) > 0)
    spacing = (t[-1] - t[0]) / (len(t) - 1) * 1e-9      # node-clock stamps: one step per 5 ms tick
    assert 0.0045 <= spacing <= 0.02, spacing            # (later ticks on a loaded machine)
    assert len(h.out["innovation"]) > 5


@pytest.mark.parametrize("params,name,words", [
    ({"correction_every": 2.5}, "correction_every", ["an integer in [1, 1000000]", "double 2.5"]),
    ({"correction_every": 0}, "correction_every", ["an integer in [1, 1000000]", "integer 0"]),
    ({"reorder_window": "fast"}, "reorder_window", ["a number >= 0", "string 'fast'"]),
    ({"inputs": ["/a:data", "/b:data"]}, "inputs", ["1 channel", "array of 2"]),
    ({"Q": [1.0, 2.0, 3.0]}, "Q", ["1 numbers (diagonal)", "7 numbers (diagonal)", "array of 3"]),
    ({"mode": "fast"}, "mode", ["'data'", "'timer'", "string 'fast'"]),
    ({"time_jump_threshold": 0.01}, "time_jump_threshold", ["> reorder_window", "double 0.01"]),
    ({"qos_depth": -1}, "qos_depth", ["an integer in [0, 100000]", "integer -1"]),
    ({"mahalanobis_gate": -2.0}, "mahalanobis_gate", ["a number >= 0", "-2"]),
])
def test_bad_parameters_are_named(ros_context, params, name, words):
    from rclpy.parameter import Parameter

    with pytest.raises(ParameterError) as info:
        KalmanNode(context=ros_context, parameter_overrides=[Parameter("model_file", value=str(LINSYS2))]
                   + [Parameter(k, value=v) for k, v in params.items()])
    text = str(info.value)
    assert text.startswith(f"parameter '{name}': expected ")
    for w in words:
        assert w in text, text


def test_integers_are_accepted_where_floats_are_expected(ros_context):
    from rclpy.parameter import Parameter

    node = KalmanNode(context=ros_context, parameter_overrides=[
        Parameter("model_file", value=str(LINSYS2)), Parameter("reorder_window", value=0),
        Parameter("time_jump_threshold", value=2), Parameter("R", value=[1]),
        Parameter("Q", value=[1, 1, 1, 1, 1, 1, 1]), Parameter("prediction_period", value=0.005)])
    try:
        assert node.values["reorder_window"] == 0.0 and isinstance(node.values["time_jump_threshold"], float)
        np.testing.assert_array_equal(node.estimator.system.R, [[1.0]])
    finally:
        node.destroy_node()


BAD_FILES = [
    ("/**:\n  ros__parameters:\n    correction_every: ten\n",
     ["parameter 'correction_every'", "an integer in [1, 1000000]", "string 'ten'"]),
    ("/**:\n  ros__parameters:\n    reoder_window: 0.1\n", ["unknown parameter 'reoder_window'"]),
    ("/**:\n  ros__parameters:\n    model_file: /nonexistent/model.yaml\n",
     ["model file /nonexistent/model.yaml: no such file"]),
    ("/**:\n  ros__parameters:\n    outputs: [\"/robot_arm/joint_states:velocity[0]@moon\"]\n",
     ["parameter 'outputs[0]'", "unknown frame '@moon'"]),
    ("/**:\n  ros__parameters:\n    Q: [1, 2.5]\n   broken: [\n", ["params file", "not valid YAML", "line"]),
    ("[1, 2]\n", ["cannot start ROS"]),     # valid YAML that rcl refuses: rcl's own first line
]


def _error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("kalman_node: error:")]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    return lines[0]


@pytest.mark.parametrize("text,words", BAD_FILES)
def test_bad_params_file_gives_one_named_error_line(tmp_path, capfd, text, words):
    """The console-script main in-process (fast): exit code 2 and one line naming the problem."""
    from kf_estimator.nodes.kalman_node import main

    f = tmp_path / "params.yaml"
    f.write_text(text)
    assert main(["kalman_node", "--ros-args", "--params-file", str(f)]) == 2
    line = _error_line(capfd.readouterr().err)
    for w in words:
        assert w in line, line


def test_bad_params_file_exits_non_zero_as_a_process(tmp_path):
    f = tmp_path / "params.yaml"
    f.write_text(BAD_FILES[0][0])
    proc = subprocess.run([sys.executable, "-m", "kf_estimator.nodes.kalman_node", "--ros-args", "--params-file",
                           str(f)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "parameter 'correction_every'" in _error_line(proc.stderr)


def test_uav_two_outputs_on_point_and_imu_world_frame(ros_context, executor):
    """Seed-001 UAV model: PointStamped input, PointStamped + Imu (@world) outputs, each predicted in
    its own message type; the IMU is yawed 90 deg so its world-y acceleration is the body x value."""
    import rclpy
    from conftest import stamp_of, to_ns
    from geometry_msgs.msg import PointStamped
    from rclpy.parameter import Parameter
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    from kf_estimator.model.model_file import load_model

    uav = REPO / "config/models/seed001_uav_lateral.yaml"
    model = load_model(uav)
    N, rng = 150, np.random.default_rng(5)
    u = np.repeat(rng.choice([-0.5, 0.5], N // 10), 10).reshape(N, 1)
    x, y = np.zeros(model.n), np.empty((N, 2))
    for k in range(N):
        y[k] = model.C @ x + model.D @ u[k] + rng.standard_normal(2) * np.sqrt(np.diag(model.R))
        x = model.A @ x + model.B @ u[k] + rng.standard_normal(model.n) * np.sqrt(np.diag(model.Q))
    node = KalmanNode(context=ros_context, parameter_overrides=[
        Parameter("model_file", value=str(uav)), Parameter("inputs", value=["/uav/setpoint:point.y"]),
        Parameter("outputs", value=["/uav/position:point.y", "/uav/imu:linear_acceleration.y@world"]),
        Parameter("qos", value="reliable"), Parameter("qos_depth", value=0), Parameter("flush_timeout", value=0.2)])
    peer = rclpy.create_node("uav_peer", context=ros_context)
    executor.add_node(node)
    executor.add_node(peer)
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    got = {"pos": [], "acc": []}
    peer.create_subscription(PointStamped, "/kalman_node/predicted/position_point_y",
                             lambda m: got["pos"].append((to_ns(m.header.stamp), m.point.y)), qos)
    peer.create_subscription(Imu, "/kalman_node/predicted/imu_linear_acceleration_y",
                             lambda m: got["acc"].append((to_ns(m.header.stamp), m.linear_acceleration.y)), qos)
    pubs = [peer.create_publisher(cls, t, qos) for cls, t in
            ((PointStamped, "/uav/setpoint"), (PointStamped, "/uav/position"), (Imu, "/uav/imu"))]
    assert spin_until(executor, lambda: all(p.get_subscription_count() for p in pubs), 10.0)
    yaw90 = (0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4))
    for k in range(N):
        t = 1_700_000_000_000_000_000 + k * 10_000_000
        sp, pos, imu = PointStamped(), PointStamped(), Imu()
        for msg in (sp, pos, imu):
            msg.header.stamp = stamp_of(t)
        sp.point.y, pos.point.y = float(u[k, 0]), float(y[k, 0])
        imu.orientation.x, imu.orientation.y, imu.orientation.z, imu.orientation.w = yaw90
        imu.linear_acceleration.x = float(y[k, 1])          # body x = world y under a 90 deg yaw
        imu.linear_acceleration.y = 7.0                      # body y = world -x: must not be read
        for p, msg in zip(pubs, (sp, pos, imu)):
            p.publish(msg)
        executor.spin_once(timeout_sec=0.0)
    assert spin_until(executor, lambda: len(got["pos"]) >= N and len(got["acc"]) >= N, 20.0), node.summary()
    tr = run(build_estimator("kalman", model), u, y)
    np.testing.assert_allclose([v for _, v in got["pos"]], tr.y_pred[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose([v for _, v in got["acc"]], tr.y_pred[:, 1], rtol=0, atol=1e-9)
    assert [t for t, _ in got["acc"]] == [1_700_000_000_000_000_000 + k * 10_000_000 for k in range(N)]
    assert node.counters.processed == 3 * N


def test_a_topic_published_with_another_type_is_reported(ros_context, executor):
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import Float64

    h = Harness(ros_context, executor, KalmanNode)
    other = Context()                       # another participant (one participant has one type per topic)
    rclpy.init(context=other)
    try:
        stranger = rclpy.create_node("stranger", context=other)
        stranger.create_publisher(Float64, "/robot_arm/motor_torque", 10)
        assert spin_until(executor, lambda: bool(h.node.type_mismatches()), 10.0)
        assert h.node.type_mismatches() == ["/robot_arm/motor_torque is published as std_msgs/msg/Float64, "
                                            "expected geometry_msgs/msg/WrenchStamped"]
        h.node.publish_diagnostics()
    finally:
        rclpy.shutdown(context=other)


def test_timer_mode_runs_on_sim_time(ros_context, executor):
    """mode timer + use_sim_time: steps follow /clock (as from bag_player --clock), stamped with sim time."""
    from rosgraph_msgs.msg import Clock

    h = Harness(ros_context, executor, KalmanNode, mode="timer", use_sim_time=True)
    clock = h.tester.create_publisher(Clock, "/clock", 10)
    assert spin_until(executor, lambda: clock.get_subscription_count() > 0, 5.0)
    t = 1_700_000_000_000_000_000
    for _ in range(100):
        t += 5_000_000
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(t, 1_000_000_000)
        clock.publish(msg)
        spin_for(executor, 0.004)
    assert spin_until(executor, lambda: len(h.out["predicted"]) >= 20, 5.0), h.node.summary()
    stamps_ns = [s for s, _ in h.out["predicted"]]
    assert all(1_700_000_000_000_000_000 < s <= t for s in stamps_ns)


@pytest.mark.parametrize("node_cls", [KalmanNode, EKFNode, UKFNode, PFNode])
def test_shipped_params_files_load_and_state_the_defaults(node_cls):
    """config/<node>.yaml is accepted by its node, and every value in it is the built-in default."""
    import rclpy
    import yaml
    from rclpy.context import Context

    path = REPO / "config" / f"{node_cls.NODE_NAME}.yaml"
    doc = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
    ctx, bare = Context(), Context()
    rclpy.init(context=ctx, args=["x", "--ros-args", "--params-file", str(path)])
    rclpy.init(context=bare)
    nodes = []
    try:
        from_file = node_cls(context=ctx)
        nodes.append(from_file)
        defaults = node_cls(context=bare)
        nodes.append(defaults)
        assert set(doc) <= set(from_file.values)
        for key, value in doc.items():
            assert from_file.values[key] == value, key
        assert from_file.values == defaults.values
    finally:
        for node in nodes:   # destroyed here, not left to Context.shutdown
            node.destroy_node()
        rclpy.shutdown(context=ctx)
        rclpy.shutdown(context=bare)


def test_executor_choice_and_fallback_without_the_events_executor(ros_context, monkeypatch):
    """KF_ESTIMATOR_EXECUTOR picks the executor; an rclpy without rclpy.experimental (Humble, Jazzy)
    or with an EventsExecutor that does not start falls back under auto and is refused under events."""
    from rclpy.executors import SingleThreadedExecutor

    from kf_estimator.nodes import executor as ex_mod

    ex, kind = ex_mod.make_executor(ros_context, "single_threaded")
    assert kind == "single_threaded" and isinstance(ex, SingleThreadedExecutor)
    ex.shutdown()
    ex, kind = ex_mod.make_executor(ros_context, "auto", timers=True)   # mode: timer
    assert kind == "single_threaded" and isinstance(ex, SingleThreadedExecutor)
    ex.shutdown()
    monkeypatch.setenv(ex_mod.ENV, "fastest")
    with pytest.raises(ex_mod.ExecutorChoiceError, match=r"KF_ESTIMATOR_EXECUTOR: expected one of auto, events, "
                                                         r"single_threaded, found 'fastest'"):
        ex_mod.make_executor(ros_context)

    monkeypatch.setenv(ex_mod.ENV, "auto")
    monkeypatch.setitem(sys.modules, "rclpy.experimental", None)     # import fails as on Jazzy
    assert ex_mod.events_executor_class() is None
    ex, kind = ex_mod.make_executor(ros_context)
    assert kind == "single_threaded" and isinstance(ex, SingleThreadedExecutor)
    ex.shutdown()
    with pytest.raises(ex_mod.ExecutorChoiceError, match="no rclpy.experimental.EventsExecutor"):
        ex_mod.make_executor(ros_context, "events")

    def broken(**_: object) -> None:
        raise RuntimeError("undefined symbol")

    monkeypatch.setattr(ex_mod, "events_executor_class", lambda: broken)
    ex, kind = ex_mod.make_executor(ros_context, "auto")
    assert kind == "single_threaded" and isinstance(ex, SingleThreadedExecutor)
    ex.shutdown()
    with pytest.raises(ex_mod.ExecutorChoiceError, match="does not start: undefined symbol"):
        ex_mod.make_executor(ros_context, "events")


def test_events_executor_runs_the_node_timers_and_reset_service(ros_context):
    """The node spun by rclpy's EventsExecutor: the core's numbers, the diagnostics timer, ~/reset."""
    from kf_estimator.nodes.executor import events_executor_class, make_executor

    if events_executor_class() is None:
        pytest.skip("this rclpy has no rclpy.experimental.EventsExecutor")
    from std_srvs.srv import Trigger

    ex, kind = make_executor(ros_context, "events")
    assert kind == "events"
    try:
        u, y, _ = simulate_linsys2(300, seed=23)
        h = Harness(ros_context, ex, KalmanNode)
        h.send(u, y)
        h.wait_predicted(300)
        spin_for(ex, 0.1)
        check_against_core(h, core("kalman", u, y), 300)
        assert spin_until(ex, lambda: h.diagnostics.get("steps") == "300", 5.0), h.diagnostics   # 0.2 s timer
        client = h.tester.create_client(Trigger, "/kalman_node/reset")
        assert spin_until(ex, client.service_is_ready, 5.0)
        future = client.call_async(Trigger.Request())
        assert spin_until(ex, future.done, 5.0) and future.result().success
        assert h.node.counters.resets == 1
        h.close()
    finally:
        ex.shutdown(timeout_sec=1.0)


def test_an_unsubscribed_output_is_published_once_someone_subscribes(ros_context, executor):
    """~/state without a subscriber is not built; a late subscriber gets every later step's x(k|k)
    (the core's), and the step counters count the skipped steps too."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    u, y, _ = simulate_linsys2(200, seed=24)
    h = Harness(ros_context, executor, KalmanNode)
    assert h.node.pub_state.get_subscription_count() == 0
    assert h.node.pub_state.qos_profile.durability.name == "VOLATILE"   # late joiners get nothing old anyway
    h.send(u[:100], y[:100])
    h.wait_predicted(100)
    spin_for(executor, 0.1)
    assert h.node.counters.steps == 100
    states: list[tuple[int, list[float]]] = []
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    h.tester.create_subscription(Float64MultiArray, "/kalman_node/state",
                                 lambda m: states.append((m.layout.dim[0].size, list(m.data))), qos)
    assert spin_until(executor, lambda: h.node.pub_state.get_subscription_count() == 1, 10.0)
    h.send(u[100:], y[100:], t0=100.0 + 100 * 0.005)
    h.wait_predicted(200)
    assert spin_until(executor, lambda: len(states) >= 100, 10.0)
    spin_for(executor, 0.1)
    tr = core("kalman", u, y)
    check_against_core(h, tr, 200)
    assert len(states) == 100 and {n for n, _ in states} == {h.node.model.n}
    np.testing.assert_allclose([x for _, x in states], tr.x[100:], rtol=0, atol=1e-12)
    assert h.node.counters.steps == 200 and h.node.counters.corrections == 200
    assert spin_until(executor, lambda: h.diagnostics.get("steps") == "200", 5.0)


def test_a_refused_publish_is_counted_and_the_step_goes_on(ros_context, executor, monkeypatch):
    """The middleware refusing an output message (RCLError, e.g. a full keep-all history) neither
    raises out of the step nor stops the other outputs: counted in publish_errors, WARN."""
    from kf_estimator.nodes import outputs

    u, y, _ = simulate_linsys2(50, seed=2)
    h = Harness(ros_context, executor, KalmanNode)
    target = h.node.pub_std[0]
    original = type(target).publish

    def refuse(self, msg):
        if self is target:
            raise outputs.RCLError("Failed to publish: cannot publish data")
        return original(self, msg)

    monkeypatch.setattr(type(target), "publish", refuse)
    h.send(u, y)
    h.wait_predicted(50)
    spin_for(executor, 0.1)
    assert h.node.counters.publish_errors == 50 and h.node.counters.callback_errors == 0
    assert len(h.out["predicted"]) == 50 and h.node.counters.steps == 50
    h.node.publish_diagnostics()
    assert spin_until(executor, lambda: h.diagnostics.get("publish_errors") == "50", 5.0), h.diagnostics
    accounted(h, 100)
