"""The parameters part of the nodes: spec defaults, the common rule, the params-file pre-check and
the one error root of the node errors (no ROS); then runtime changes through the node's own
SetParameters / DescribeParameters services (own Context, isolated domain, bounded waits)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import LINSYS2, Harness, call_service, simulate_linsys2, spin_for, spin_until

from kf_estimator.errors import KfEstimatorError
from kf_estimator.nodes.common_params import COMMON, check_common
from kf_estimator.nodes.params import ParameterError, validate_all, with_defaults
from kf_estimator.nodes.params_file import check_params_files, params_files, ros_parameters, yaml_kind


def test_every_user_facing_node_error_derives_from_the_one_root():
    from kf_estimator.nodes.errors import StartupError
    from kf_estimator.nodes.executor import ExecutorChoiceError
    from kf_estimator.nodes.messages import MessageTypeError

    for cls in (StartupError, ParameterError, MessageTypeError, ExecutorChoiceError):
        assert issubclass(cls, KfEstimatorError), cls


def test_with_defaults_replaces_only_the_named_defaults():
    specs = with_defaults(COMMON, {"model_file": "", "horizon": 3})
    by_name = {s.name: s for s in specs}
    assert by_name["model_file"].default == "" and by_name["horizon"].default == 3
    assert [s.name for s in specs] == [s.name for s in COMMON]
    assert all(a == b for a, b in zip(specs, COMMON) if a.name not in ("model_file", "horizon"))


def test_the_runtime_changeable_parameters_are_the_documented_ones_and_the_rest_is_read_only():
    from kf_estimator.nodes.param_table import NODES
    from kf_estimator.nodes.params import descriptor

    assert {s.name for s in COMMON if s.runtime_changeable} == {
        "Q", "R", "correction_every", "horizon", "mahalanobis_gate", "sensor_timeout", "diagnostics_period",
        "frame_id", "model_file"}
    for cls in NODES:
        for spec in cls.PARAMETERS:   # a node's own parameters shape its estimator: read once
            assert not spec.runtime_changeable and descriptor(spec).read_only, (cls.NODE_NAME, spec.name)


def test_time_jump_threshold_must_exceed_the_reorder_window():
    values = validate_all(COMMON, {"reorder_window": 0.5, "time_jump_threshold": 0.5})
    with pytest.raises(ParameterError, match=r"parameter 'time_jump_threshold': expected a number > reorder_window"):
        check_common(values)
    check_common(validate_all(COMMON, {}))


def test_params_files_are_the_ones_after_ros_args():
    args = ["prog", "--params-file", "not_ros.yaml", "--ros-args", "--params-file", "a.yaml", "-p", "x:=1",
            "--", "--params-file", "tool.yaml", "--ros-args", "--params-file", "b.yaml"]
    assert params_files(args) == ["a.yaml", "b.yaml"]


def test_ros_parameters_walks_every_node_and_dots_nested_names():
    doc = {"/**": {"ros__parameters": {"a": 1, "group": {"b": [1.0], "c": {"d": "x"}}}},
           "ns": {"node": {"ros__parameters": {"e": []}}}}
    assert ros_parameters(doc) == [("a", 1), ("group.b", [1.0]), ("group.c.d", "x"), ("e", [])]
    assert ros_parameters(["not", "a", "dict"]) == []


@pytest.mark.parametrize("x, kind", [(True, "bool"), (1, "integer"), (1.0, "double"), ("s", "str")])
def test_yaml_kind_is_rcls_type(x, kind):
    assert yaml_kind(x) == kind


def _check(tmp_path, body: str) -> str | None:
    path = tmp_path / "p.yaml"
    path.write_text(body)
    return check_params_files(["prog", "--ros-args", "--params-file", str(path)], COMMON)


def test_precheck_names_an_empty_list_and_a_mixed_list(tmp_path):
    empty = _check(tmp_path, "/**:\n  ros__parameters:\n    Q: []\n")
    assert empty is not None and "parameter 'Q': expected a list of numbers or unset, found an empty list" in empty
    mixed = _check(tmp_path, "/**:\n  ros__parameters:\n    R: [1, 2.0]\n")
    assert mixed is not None and "parameter 'R'" in mixed and "e.g. 1.0 instead of 1" in mixed
    other = _check(tmp_path, "/**:\n  ros__parameters:\n    unknown_list: [1, 'a']\n")
    assert other is not None and "expected a list of one type" in other and "e.g. 1.0" not in other


def test_precheck_leaves_good_files_alone_and_names_unreadable_ones(tmp_path):
    assert _check(tmp_path, "/**:\n  ros__parameters:\n    R: [1.0, 2.0]\n    horizon: 2\n") is None
    syntax = _check(tmp_path, "/**:\n  ros__parameters: [unclosed\n")   # the bounded loader names file and line
    assert syntax.startswith(f"params file {tmp_path / 'p.yaml'}: not valid YAML") and "line" in syntax
    missing = check_params_files(["prog", "--ros-args", "--params-file", str(tmp_path / "missing.yaml")], COMMON)
    assert missing == f"params file {tmp_path / 'missing.yaml'}: no such file"


# -- runtime changes through the node's own parameter services (own Context, isolated domain) ----------
BJ = LINSYS2.parent / "seed000_bj_ss.yaml"    # n = 8 (linsys2: n = 7), same input, output and Ts


class ParamClient:
    """rcl_interfaces SetParameters / DescribeParameters clients of the harness's node, bounded waits."""

    def __init__(self, h) -> None:
        from rcl_interfaces.srv import DescribeParameters, SetParameters

        self.h = h
        name = f"/{h.node.get_name()}"
        self.set_client = h.tester.create_client(SetParameters, f"{name}/set_parameters")
        self.describe_client = h.tester.create_client(DescribeParameters, f"{name}/describe_parameters")
        assert spin_until(h.executor, lambda: self.set_client.service_is_ready()
                          and self.describe_client.service_is_ready(), 10.0), "parameter services not ready"

    def set(self, **values):
        """The SetParametersResult of one set_parameters call per name (in order)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        out = []
        for name, value in values.items():
            request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
            out.append(call_service(self.h.executor, self.set_client, request).results[0])
        return out[0] if len(out) == 1 else out

    def describe(self, *names):
        from rcl_interfaces.srv import DescribeParameters

        request = DescribeParameters.Request(names=list(names))
        return call_service(self.h.executor, self.describe_client, request).descriptors


@pytest.fixture
def harness(ros_context, executor):
    pytest.importorskip("rclpy")
    from kf_estimator.nodes.kalman_node import KalmanNode

    h = Harness(ros_context, executor, KalmanNode)
    try:
        yield h, ParamClient(h)
    finally:
        h.close()


def _feed(h, u, y, t0: float) -> None:
    """Publish the samples at t0 + k Ts and wait until the node processed all of them."""
    before = h.node.counters.processed
    h.send(u, y, t0=t0)
    assert spin_until(h.executor, lambda: h.node.counters.processed - before == 2 * len(y), 20.0), h.node.summary()
    spin_for(h.executor, 0.3)


def test_correction_every_set_at_runtime_changes_the_correction_cadence(harness):
    h, client = harness
    u, y, _ = simulate_linsys2(400, seed=1)
    _feed(h, u[:200], y[:200], t0=100.0)
    first = len(h.out["innovation"])
    assert first >= 190                                    # corrections on (almost) every step
    result = client.set(correction_every=10)
    assert result.successful, result.reason
    assert h.node.every == 10 and h.node.get_parameter("correction_every").value == 10
    n0 = len(h.out["innovation"])
    _feed(h, u[200:], y[200:], t0=101.0)
    stamps = np.array([t for t, _ in h.out["innovation"][n0:]])
    assert 15 <= len(stamps) <= 21, len(stamps)            # 200 steps, one correction in ten
    assert np.all(np.diff(stamps) == 10 * 5_000_000)       # exactly every 10th step of the 5 ms grid


def test_refused_changes_answer_why_and_change_nothing(harness, tmp_path):
    h, client = harness
    broken = tmp_path / "broken.yaml"
    broken.write_text("format: kf_estimator/model/v1\nA: [[1, 2]\n")
    cases = {
        "correction_every": (-1, ["correction_every", "-1"]),            # rclpy's range check (the descriptor)
        "horizon": ("ten", ["parameter 'horizon': expected an integer in [0, 100000]", "string 'ten'"]),
        "sensor_timeout": (0.0, ["parameter 'sensor_timeout': expected a number in (0, 86400]", "double 0.0"]),
        "inputs": (["/a:data"], ["read-only", "inputs"]),                  # rclpy's read-only answer
        "model_file": (str(tmp_path / "missing.yaml"), ["model_file", "missing.yaml", "no such file"]),
        "R": ([1.0, 2.0, 3.0], ["parameter 'R'", "1 numbers (diagonal)", "array of 3"]),
    }
    for name, (value, words) in cases.items():
        before = h.node.get_parameter(name).value
        result = client.set(**{name: value})
        assert not result.successful, name
        for w in words:
            assert w in result.reason, (name, result.reason)
        after = h.node.get_parameter(name).value
        assert (list(after) if isinstance(after, (list, tuple)) or hasattr(after, "tolist") else after) == \
            (list(before) if hasattr(before, "__len__") and not isinstance(before, str) else before), name
    assert h.node.every == 1 and h.node.values["correction_every"] == 1 and h.node.model_swaps == 0


def test_model_swap_rebuilds_on_a_new_state_size_and_a_broken_model_keeps_the_old_one(harness, tmp_path):
    from std_msgs.msg import Float64MultiArray

    h, client = harness
    sizes: list[int] = []
    h.tester.create_subscription(Float64MultiArray, f"/{h.node.get_name()}/state",
                                 lambda m: sizes.append(len(m.data)), 100)
    spin_until(h.executor, lambda: h.node.pub_state.get_subscription_count() > 0, 5.0)
    u, y, _ = simulate_linsys2(300, seed=2)
    _feed(h, u[:100], y[:100], t0=100.0)
    assert sizes and set(sizes) == {7}

    broken = tmp_path / "broken.yaml"
    broken.write_text("format: kf_estimator/model/v1\nname: broken\nA: [[1.0, 2.0]]\n")
    result = client.set(model_file=str(broken))
    assert not result.successful and "parameter 'model_file'" in result.reason and "broken.yaml" in result.reason
    wrong_period = tmp_path / "slow.yaml"
    wrong_period.write_text(LINSYS2.read_text().replace("Ts: 0.005", "Ts: 0.01"))
    result = client.set(model_file=str(wrong_period))
    assert not result.successful and "0.01 s" in result.reason and "0.005 s" in result.reason, result.reason
    two_outputs = LINSYS2.parent / "seed001_uav_lateral.yaml"
    result = client.set(model_file=str(two_outputs))
    assert not result.successful and "outputs" in result.reason, result.reason
    _feed(h, u[100:200], y[100:200], t0=101.0)             # the old model keeps going
    assert set(sizes) == {7} and h.node.model.n == 7 and h.node.model_swaps == 0

    result = client.set(model_file=str(BJ))
    assert result.successful, result.reason
    assert h.node.model.n == 8 and h.node.estimator.n == 8 and h.node.model_swaps == 1
    n_before = len(sizes)
    _feed(h, u[200:], y[200:], t0=102.0)
    assert set(sizes[n_before:]) == {8}
    h.node.publish_diagnostics()
    assert spin_until(h.executor, lambda: h.diagnostics.get("model_swaps") == "1", 5.0), h.diagnostics


def test_R_set_at_runtime_goes_on_from_the_running_state(harness):
    h, client = harness
    u, y, model = simulate_linsys2(100, seed=3)
    _feed(h, u, y, t0=100.0)
    x, P = h.node.estimator.x.copy(), h.node.estimator.P.copy()
    result = client.set(R=[0.5])
    assert result.successful, result.reason
    np.testing.assert_array_equal(h.node.estimator.system.R, [[0.5]])
    np.testing.assert_array_equal(h.node.estimator.x, x)
    np.testing.assert_array_equal(h.node.estimator.P, P)
    assert h.node.model_swaps == 0


def test_R_set_at_runtime_keeps_the_running_model_when_its_file_changed_on_disk(ros_context, executor, tmp_path):
    from kf_estimator.nodes.kalman_node import KalmanNode

    model_file = tmp_path / "model.yaml"
    model_file.write_text(LINSYS2.read_text())
    h = Harness(ros_context, executor, KalmanNode, model_file=str(model_file))
    try:
        client = ParamClient(h)
        u, y, _ = simulate_linsys2(200, seed=4)
        _feed(h, u[:100], y[:100], t0=100.0)
        model_file.write_text(BJ.read_text())             # re-identified into the same file: n = 8
        x, P = h.node.estimator.x.copy(), h.node.estimator.P.copy()
        result = client.set(R=[0.5])
        assert result.successful, result.reason
        assert h.node.model.n == 7 and h.node.estimator.n == 7 and h.node.model_swaps == 0
        np.testing.assert_array_equal(h.node.estimator.system.R, [[0.5]])
        np.testing.assert_array_equal(h.node.estimator.x, x)
        np.testing.assert_array_equal(h.node.estimator.P, P)
        before = len(h.out["innovation"])
        _feed(h, u[100:], y[100:], t0=101.0)               # the running model goes on
        assert len(h.out["innovation"]) - before >= 90
        result = client.set(model_file=str(model_file))    # the new file is taken when asked for
        assert result.successful, result.reason
        assert h.node.model.n == 8 and h.node.model_swaps == 1
    finally:
        h.close()


def test_the_other_changeable_parameters_are_taken_by_the_next_steps(harness):
    from sensor_msgs.msg import JointState

    h, client = harness
    frames: list[str] = []
    h.tester.create_subscription(JointState, f"/{h.node.get_name()}/predicted/joint_states_velocity_0",
                                 lambda m: frames.append(m.header.frame_id), 100)
    results = client.set(frame_id="map", diagnostics_period=0.05, mahalanobis_gate=25.0, sensor_timeout=2.0,
                         horizon=0)
    assert all(r.successful for r in results), [r.reason for r in results]
    assert h.node._diagnostics_timer.timer_period_ns == 50_000_000
    assert h.node.gate is not None and h.node.gate.threshold == 25.0
    assert h.node.watch.timeout == 2_000_000_000
    refused = client.set(horizon=5)   # started without ~/forecast publishers
    assert not refused.successful and "parameter 'horizon': expected 0" in refused.reason, refused.reason
    u, y, _ = simulate_linsys2(60, seed=5)
    _feed(h, u, y, t0=100.0)
    assert frames and set(frames) == {"map"}
    assert client.set(mahalanobis_gate=0.0).successful and h.node.gate is None


def test_the_diagnostics_timer_remade_at_runtime_counts_a_failing_report(harness):
    h, client = harness

    def boom() -> None:
        raise RuntimeError("report failed")

    h.node.publish_diagnostics = boom   # an instance attribute: what either timer calls from now on
    try:
        assert client.set(diagnostics_period=0.05).successful
        before = h.node.counters.callback_errors
        spin_for(h.executor, 0.5)        # an unguarded timer's exception would escape spin_once here
        assert h.node.counters.callback_errors - before >= 3
    finally:
        del h.node.publish_diagnostics


def test_descriptors_are_the_docs_tables(harness):
    """``ros2 param describe`` (DescribeParameters) shows the ParamSpec: description, what it accepts,
    read-only, and the range."""
    from rcl_interfaces.msg import ParameterType  # noqa: F401  (the message package is there)

    h, client = harness
    specs = {s.name: s for s in h.node.parameter_specs()}
    described = client.describe(*specs)
    for d in described:
        spec = specs[d.name]
        assert d.description == spec.description and d.additional_constraints == spec.expected()
        assert d.read_only == (not spec.runtime_changeable)
    by_name = {d.name: d for d in described}
    r = by_name["correction_every"].integer_range[0]
    assert (r.from_value, r.to_value) == (1, 1_000_000)
    f = by_name["prediction_period"].floating_point_range[0]
    assert (f.from_value, f.to_value) == (1e-6, 3600.0)
    assert by_name["inputs"].read_only and not by_name["model_file"].read_only


# -- reliability: hostile parameter values give one named line (exit 2), never a crash or a huge allocation ---
@pytest.mark.parametrize("node, arg, words", [
    ("kalman_node", "qos_depth:=100000000000000000000000", ["'qos_depth'", "in [0, 100000]", "1e+23"]),
    ("pf_node", "particles:=2e9", ["'particles'", "in [2, 1000000]", "2000000000.0"]),
    ("kalman_node", "prediction_period:=1e-12", ["'prediction_period'", "in [1e-06, 3600]", "1e-12"]),
    ("kalman_node", "diagnostics_period:=0.0000000001", ["'diagnostics_period'", "in [0.001, 3600]", "1e-10"]),
    ("kalman_node", "qos_overrides./robot_arm/joint_states.subscription.reliability:=sure",
     ["qos_overrides./robot_arm/joint_states.subscription.reliability", "'best_effort'", "string 'sure'"]),
])
def test_out_of_range_values_are_one_named_line(node, arg, words, capfd):
    import importlib

    main = importlib.import_module(f"kf_estimator.nodes.{node}").main
    assert main([node, "--ros-args", "-p", arg]) == 2
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith(f"{node}: error: ")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], lines[0]


def test_a_model_period_that_rounds_to_nothing_is_refused_by_name(ros_context, tmp_path):
    from rclpy.parameter import Parameter

    from kf_estimator.nodes.common_params import check_period
    from kf_estimator.nodes.kalman_node import KalmanNode

    assert check_period(0.005, "x") == 5_000_000
    for bad in (1e-10, 4e-7, 7200.0):
        with pytest.raises(ParameterError, match=r"parameter 'prediction_period': expected a period in \[1e-06"):
            check_period(bad, "the model's Ts")
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text(LINSYS2.read_text().replace("Ts: 0.005", "Ts: 4.0e-7"))
    try:
        node = KalmanNode(context=ros_context, parameter_overrides=[Parameter("model_file", value=str(tiny))])
    except ValueError as exc:   # the model loader's own check or the node's, both named and one line
        assert "Ts" in str(exc) and "\n" not in str(exc), exc
    else:  # pragma: no cover - the node must not start on it
        node.destroy_node()
        pytest.fail("a 400 ns model period was taken")


def test_armax_rls_node_runs_the_demo_with_no_parameters(ros_context):
    from kf_estimator.nodes.armax_rls_node import ArmaxRlsNode

    node = ArmaxRlsNode(context=ros_context)
    try:
        assert node.estimator.Ts == 0.005 and node.model.m == 1 and node.model.p == 1
        assert list(node.estimator.parameter_names) == ["a1", "a2", "b1", "b2", "c1"]   # orders [2, 2, 1, 1]
        assert node.values["forgetting_factor"] == 0.995 and node.values["variance_window"] == 200
    finally:
        node.destroy_node()


def test_qos_overrides_in_the_ros_convention_win_over_qos(ros_context):
    from rclpy.parameter import Parameter
    from rclpy.qos import ReliabilityPolicy

    from kf_estimator.nodes.kalman_node import KalmanNode

    node = KalmanNode(context=ros_context, parameter_overrides=[
        Parameter("model_file", value=str(LINSYS2)), Parameter("qos", value="reliable"),
        Parameter("qos_overrides./robot_arm/joint_states.subscription.reliability", value="best_effort"),
        Parameter("qos_overrides./robot_arm/joint_states.subscription.depth", value=7)])
    try:
        subs = {s.topic_name: s.qos_profile for s in node.input_subscriptions}
        assert subs["/robot_arm/joint_states"].reliability == ReliabilityPolicy.BEST_EFFORT
        assert subs["/robot_arm/joint_states"].depth == 7
        assert subs["/robot_arm/motor_torque"].reliability == ReliabilityPolicy.RELIABLE
        assert node.describe_parameter("qos_overrides./robot_arm/joint_states.subscription.depth").read_only
    finally:
        node.destroy_node()


def test_shipped_params_files_hold_the_built_in_defaults():
    """config/<node>.yaml say "every value shown is the built-in default": the node started
    without them does the same (armax_rls_node's orders / prediction_period: its demo values,
    built in when there is no model file)."""
    import yaml
    from conftest import REPO

    from kf_estimator.nodes.armax_rls_node import DEMO_ORDERS, DEMO_PERIOD_S
    from kf_estimator.nodes.param_table import NODES

    for cls in NODES:
        doc = yaml.safe_load((REPO / "config" / f"{cls.NODE_NAME}.yaml").read_text())
        given = dict(ros_parameters(doc))
        defaults = {s.name: s.default for s in cls.parameter_specs()}
        if cls.NODE_NAME == "armax_rls_node":
            defaults.update(orders=DEMO_ORDERS, prediction_period=DEMO_PERIOD_S, initial_covariance=[1e4])
        for name, value in given.items():
            assert name in defaults, (cls.NODE_NAME, name)
            assert value == defaults[name], (cls.NODE_NAME, name, value, defaults[name])


def _bomb(levels: int) -> str:
    """A params file whose value is a YAML alias bomb: 9 ** levels numbers from a few hundred bytes."""
    lines = ["/**:", "  ros__parameters:", "    frame_id: x", f"    Q: &a0 [{', '.join(['1.0'] * 9)}]"]
    lines += [f"    R{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, levels + 1)]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("name, body, words", [
    ("bomb.yaml", _bomb(6).encode(), ["params file", "bomb.yaml", "alias"]),
    ("latin1.yaml", b"/**:\n  ros__parameters:\n    frame_id: \"caf\xe9\"\n", ["params file", "latin1.yaml", "UTF-8",
                                                                              "line 3"]),
    ("deep.yaml", b"/**:\n  ros__parameters:\n    Q: " + b"[" * 20000 + b"]" * 20000 + b"\n",
     ["params file", "deep.yaml", "nest"]),
    ("broken.yaml", b"/**:\n  ros__parameters:\n    Q: [1, 2.5]\n   broken: [\n", ["params file", "broken.yaml",
                                                                               "line"]),
])
def test_hostile_params_files_are_one_line_before_ros_starts(tmp_path, capfd, monkeypatch, name, body, words):
    """The node's own pre-check reads params files with the bounded YAML loader: no alias is
    expanded, no recursion runs away, bytes that are not UTF-8 are named; rcl never sees them."""
    from kf_estimator.nodes import runner
    from kf_estimator.nodes.kalman_node import KalmanNode

    monkeypatch.setattr(runner.rclpy, "init", lambda *a, **k: pytest.fail("rclpy.init called"))
    path = tmp_path / name
    path.write_bytes(body)
    assert runner.run_node(KalmanNode, ["kalman_node", "--ros-args", "--params-file", str(path)]) == 2
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and err.startswith("kalman_node: error: ") and "Traceback" not in err, err
    for w in words:
        assert w in err, err
