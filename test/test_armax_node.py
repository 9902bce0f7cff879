"""armax_rls_node in-process: a known-truth ARMAX bag replayed into it over ROS (own Context).

Oracle: the offline ArmaxTVKF run on the same samples (same numbers, sample for sample) and
the true ARMAX parameters.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import JOINTS, TORQUE, spin_until, write_arm_bag

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

TRUTH = np.array([-1.5, 0.7, 1.0, 0.5, 0.5])      # A = 1 - 1.5 q^-1 + 0.7 q^-2, B = q^-1 + 0.5 q^-2, C = 1 + 0.5 q^-1
TS = 0.005
N = 800


def armax_record(seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    from scipy.signal import lfilter

    rng = np.random.default_rng(seed)
    u = rng.standard_normal(N)
    e = 0.3 * rng.standard_normal(N)
    A = [1.0, TRUTH[0], TRUTH[1]]
    y = lfilter([0.0, TRUTH[2], TRUTH[3]], A, u) + lfilter([1.0, TRUTH[4]], A, e)
    return u.reshape(N, 1), y.reshape(N, 1)


def params(**values: object) -> list[Parameter]:
    base = {"model_file": "", "prediction_period": TS, "orders": [2.0, 2.0, 1.0, 1.0],
            "forgetting_factor": 1.0, "variance_window": 50, "qos": "reliable", "qos_depth": 0,
            "inputs": [f"{TORQUE}:wrench.torque.z"], "outputs": [f"{JOINTS}:velocity[0]"]}
    base.update(values)
    return [Parameter(k, value=v) for k, v in base.items()]


def test_node_replays_bag_and_publishes_parameters_and_variance(tmp_path: Path, ros_context, executor) -> None:
    from geometry_msgs.msg import WrenchStamped
    from rosbags.rosbag2 import Reader
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray

    from kf_estimator.estimators.armax_tvkf import ArmaxTVKF
    from kf_estimator.nodes.armax_rls_node import ArmaxRlsNode

    u, y = armax_record()
    bag = tmp_path / "armax_bag"
    count = write_arm_bag(bag, u, y, TS)

    node = ArmaxRlsNode(context=ros_context, parameter_overrides=params())
    peer = rclpy.create_node("armax_test_peer", context=ros_context)
    executor.add_node(node)
    executor.add_node(peer)
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    got: dict[str, list] = {"pred": [], "theta": [], "var": [], "oe": []}
    ns = "/armax_rls_node"
    peer.create_subscription(JointState, f"{ns}/predicted/joint_states_velocity_0",
                             lambda m: got["pred"].append(m.velocity[0]), qos)
    peer.create_subscription(Float64MultiArray, f"{ns}/parameters", lambda m: got["theta"].append(m), qos)
    peer.create_subscription(Float64MultiArray, f"{ns}/parameter_variance", lambda m: got["var"].append(m), qos)
    peer.create_subscription(Float64, f"{ns}/output_error_variance", lambda m: got["oe"].append(m.data), qos)
    pubs = {TORQUE: peer.create_publisher(WrenchStamped, TORQUE, qos),
            JOINTS: peer.create_publisher(JointState, JOINTS, qos)}
    outs = [node.pub_predicted[0], node.pub_parameters, node.pub_parameter_var, node.pub_oe_var]
    assert spin_until(executor, lambda: all(p.get_subscription_count() >= 1 for p in list(pubs.values()) + outs),
                      10.0)

    with Reader(bag) as reader:            # replay the raw CDR bytes in recorded order
        for conn, _, raw in reader.messages():
            pubs[conn.topic].publish(bytes(raw))
    assert spin_until(executor, lambda: node.counters.received >= count, 30.0), node.summary()
    node.flush()
    assert spin_until(executor, lambda: min(len(got["theta"]), len(got["oe"]), len(got["pred"])) >= N, 30.0), \
        (len(got["theta"]), node.summary())

    # the same samples offline
    ref = ArmaxTVKF([2, 2, 1, 1], TS, forgetting_factor=1.0, variance_window=50)
    y_ref = np.array([ref.step(u[k], y[k]).y_pred[0] for k in range(N)])
    np.testing.assert_allclose(got["pred"], y_ref, rtol=1e-9, atol=1e-9)
    last = got["theta"][-1]
    assert last.layout.dim[0].label == "a1,a2,b1,b2,c1" and last.layout.dim[0].size == 5
    np.testing.assert_allclose(last.data, ref.parameters, rtol=1e-9, atol=1e-12)
    var = np.asarray(got["var"][-1].data)
    np.testing.assert_allclose(var, ref.parameter_variances(), rtol=1e-9)
    assert np.all(np.abs(np.asarray(last.data) - TRUTH) < 3.0 * np.sqrt(var))
    assert got["oe"][-1] == pytest.approx(ref.output_error_variance, rel=1e-9)
    assert got["oe"][-1] == pytest.approx(0.09, rel=0.35)          # sigma^2 = 0.3^2, 50-sample window
    assert node.counters.steps == N and node.counters.corrections == N
    diag = node.diagnostic_values()
    assert float(diag["armax_a1"]) == pytest.approx(ref.parameters[0], rel=1e-5)
    assert int(diag["armax_skipped"]) == 0


@pytest.mark.parametrize("overrides, key", [
    ({"orders": [2.0, 2.0, 1.0]}, "orders"),
    ({"orders": [0.0, 0.0, 0.0, 1.0]}, "orders"),
    ({"orders": [2.0, 2.0, 1.0, -1.0]}, "orders.nk"),
    ({"forgetting_factor": 1.5}, "forgetting_factor"),
    ({"forgetting_factor": 0.0}, "forgetting_factor"),
    ({"prediction_period": 1e-9}, "prediction_period"),
    ({"variance_window": 1}, "variance_window"),
    ({"initial_parameters": [0.0, 0.0]}, "initial_parameters"),
])
def test_bad_parameters_are_named_startup_errors(ros_context, overrides, key) -> None:
    from kf_estimator.errors import KfEstimatorError
    from kf_estimator.nodes.armax_rls_node import ArmaxRlsNode

    given = params(**overrides)
    given = [p for p in given if p.value is not None]
    with pytest.raises(KfEstimatorError, match=key):
        ArmaxRlsNode(context=ros_context, parameter_overrides=given)


def test_missing_orders_without_model_file_is_a_named_error(ros_context) -> None:
    """One input takes the demo's orders (test_node_params.py); two inputs need them given."""
    from kf_estimator.errors import KfEstimatorError
    from kf_estimator.nodes.armax_rls_node import ArmaxRlsNode

    given = [p for p in params(inputs=[f"{TORQUE}:wrench.torque.z", f"{TORQUE}:wrench.torque.y"])
             if p.name != "orders"]
    with pytest.raises(KfEstimatorError, match="orders"):
        ArmaxRlsNode(context=ros_context, parameter_overrides=given)


def test_node_initialises_from_a_batch_armax_model_file(tmp_path: Path, ros_context) -> None:
    """model_file with an ARMAX polynomial (batch estimate saved as model file v1): theta(0), orders and
    sigma^2(0) come from it; no orders parameter needed."""
    from kf_estimator.data.dataset import IOData
    from kf_estimator.identification.polynomial import estimate
    from kf_estimator.model.model_file import save_model
    from kf_estimator.nodes.armax_rls_node import ArmaxRlsNode

    u, y = armax_record(seed=5)
    result = estimate(IOData(u=u, y=y, Ts=TS), "armax", [2, 2, 1, 1])
    path = tmp_path / "armax.yaml"
    save_model(result.model, path)
    given = [p for p in params(model_file=str(path)) if p.name not in ("orders", "prediction_period")]
    node = ArmaxRlsNode(context=ros_context, parameter_overrides=given)
    try:
        np.testing.assert_allclose(node.estimator.parameters, result.theta, rtol=1e-12)
        assert node.estimator.parameter_names == result.theta_names
        assert node.estimator.noise_variance == pytest.approx(result.criteria["noise_variance"], rel=1e-12)
        assert node.estimator.Ts == TS and node.model.n == 2
    finally:
        node.destroy_node()


def test_shipped_config_file_starts_the_node() -> None:
    from conftest import REPO
    from rclpy.context import Context

    from kf_estimator.nodes.armax_rls_node import ArmaxRlsNode

    ctx = Context()
    rclpy.init(context=ctx, args=["armax_rls_node", "--ros-args", "--params-file",
                                  str(REPO / "config/armax_rls_node.yaml")])
    try:
        node = ArmaxRlsNode(context=ctx)
        assert node.estimator.rls.lam == 0.995
        assert node.estimator.orders.d == 5 and node.estimator.moving_variance.window == 200
        assert node.estimator.Ts == 0.005
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
