"""The parameters part of the nodes without ROS: spec defaults, the common rule, the params-file
pre-check, and the one error root of the node errors."""
from __future__ import annotations

import pytest

from kf_estimator.errors import KfEstimatorError
from kf_estimator.nodes.common_params import COMMON, check_common
from kf_estimator.nodes.params import ParameterError, ParamSpec, validate_all, with_defaults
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


def test_precheck_leaves_good_files_and_rcls_own_errors_alone(tmp_path):
    assert _check(tmp_path, "/**:\n  ros__parameters:\n    R: [1.0, 2.0]\n    horizon: 2\n") is None
    assert _check(tmp_path, "/**:\n  ros__parameters: [unclosed\n") is None   # rcl reports YAML syntax
    assert check_params_files(["prog", "--ros-args", "--params-file", str(tmp_path / "missing.yaml")], COMMON) is None
