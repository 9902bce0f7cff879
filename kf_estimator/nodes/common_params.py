"""The parameters every estimator node has (:data:`COMMON`) and their cross-parameter rule (no rclpy).

Periods and durations are seconds on the nodes' nanosecond grid: their ranges keep every one of
them at least a microsecond (never 0 ns after rounding) and at most :data:`LONGEST_S`.
"""
from __future__ import annotations

from typing import Any, Mapping

from .params import ParameterError, ParamSpec
from .scheduler import seconds_to_ns

DEFAULT_MODEL = "config/models/robot_arm_demo.yaml"
DEFAULT_INPUTS = ["/robot_arm/motor_torque:wrench.torque.z"]
DEFAULT_OUTPUTS = ["/robot_arm/joint_states:velocity[0]"]
SHORTEST_PERIOD_S = 1e-6     # a prediction period of at least 1 us (1000 ns on the grid)
LONGEST_S = 86400.0          # a day: the longest period or duration a node takes
LONGEST_PERIOD_S = 3600.0
RUNTIME = dict(runtime_changeable=True)

COMMON: tuple[ParamSpec, ...] = (
    ParamSpec("model_file", "string", DEFAULT_MODEL,
              "model file (kf_estimator/model/v1), absolute or relative to the package share folder; at run "
              "time a new file is loaded and checked, then the estimator restarts on it", **RUNTIME),
    ParamSpec("inputs", "string_list", DEFAULT_INPUTS, "input channels TOPIC:FIELD[@world], one per model input"),
    ParamSpec("outputs", "string_list", DEFAULT_OUTPUTS,
              "measured output channels TOPIC:FIELD[@world], one per model output"),
    ParamSpec("topic_types", "string_list", None,
              "topic types TOPIC:pkg/msg/Type; a topic not listed takes its type from the recording (replay) or "
              "from its publishers on the ROS graph",
              optional=True),
    ParamSpec("prediction_period", "float", None,
              "prediction period in s (default: the model's Ts; required for a continuous model)",
              optional=True, minimum=SHORTEST_PERIOD_S, maximum=LONGEST_PERIOD_S),
    ParamSpec("correction_every", "int", 1,
              "correct on the steps k with k % N == 0 (N-step predictions in between)", minimum=1,
              maximum=1_000_000, **RUNTIME),
    ParamSpec("horizon", "int", 0, "steps of the extra forecast on ~/forecast (0: none; at run time only "
              "between values > 0 when started with one)", minimum=0, maximum=100_000, **RUNTIME),
    ParamSpec("reorder_window", "float", 0.05,
              "s of stamp time a step waits past every topic's newest stamp: the tolerance for stamps out "
              "of order within one topic (data mode)", minimum=0.0),
    ParamSpec("sensor_timeout", "float", 0.5, "s without a measurement before a sensor counts as timed out",
              minimum=0.0, strict=True, maximum=LONGEST_S, **RUNTIME),
    ParamSpec("time_jump_threshold", "float", 1.0, "backward/forward stamp jump in s that resets the estimator",
              minimum=0.0, strict=True, maximum=LONGEST_S),
    ParamSpec("flush_timeout", "float", 0.5,
              "s of silence (steady clock) after which the reorder buffer is processed (0: never)", minimum=0.0,
              maximum=3600.0),
    ParamSpec("Q", "float_list", None, "process noise covariance override (diagonal or row-major full; at run "
              "time the filter goes on with its state)", optional=True, **RUNTIME),
    ParamSpec("R", "float_list", None, "measurement noise covariance override (diagonal or row-major full; at "
              "run time the filter goes on with its state)", optional=True, **RUNTIME),
    ParamSpec("x0", "float_list", None, "initial state override (n numbers)", optional=True),
    ParamSpec("P0", "float_list", None, "initial covariance override (diagonal or row-major full)", optional=True),
    ParamSpec("qos", "string", "sensor_data", "subscription QoS", choices=("sensor_data", "reliable")),
    ParamSpec("qos_depth", "int", 100, "history depth of the subscriptions and publishers (0: keep all)",
              minimum=0, maximum=100_000),
    ParamSpec("frame_id", "string", "", "frame_id of published messages (empty: the measurement's)", **RUNTIME),
    ParamSpec("mode", "string", "data", "scheduling mode", choices=("data", "timer")),
    ParamSpec("diagnostics_period", "float", 1.0, "s between /diagnostics messages", minimum=0.001,
              maximum=3600.0, **RUNTIME),
    ParamSpec("mahalanobis_gate", "float", 0.0,
              "skip a measured entry whose squared Mahalanobis distance e^2 / S exceeds this (chi-square, "
              "1 dof: 25 = 5 sigma, 5.7e-7 of good entries); 0: no gating", minimum=0.0, **RUNTIME),
    ParamSpec("managed", "bool", False,
              "a managed (lifecycle) node: starts unconfigured, steps only while active (ros2 lifecycle set)"),
)


def check_common(values: Mapping[str, Any]) -> None:
    """The rules between common parameters (validated values); raises ParameterError."""
    if values["time_jump_threshold"] <= values["reorder_window"]:
        raise ParameterError("time_jump_threshold", f"a number > reorder_window ({values['reorder_window']:g})",
                             values["time_jump_threshold"])


def check_period(seconds: float, source: str) -> int:
    """The prediction period in ns of an estimator whose period comes from ``source`` (e.g. the
    model's Ts); ParameterError naming ``prediction_period`` outside its range, so that no grid
    step, rate or timer is ever computed from a period that rounds to 0 ns."""
    ns = seconds_to_ns(seconds)
    if not (SHORTEST_PERIOD_S <= seconds <= LONGEST_PERIOD_S and ns > 0):
        raise ParameterError("prediction_period", f"a period in [{SHORTEST_PERIOD_S:g}, {LONGEST_PERIOD_S:g}] s "
                             f"(it is {source})", seconds)
    return ns


QOS_OVERRIDES = {
    "history": ("keep_last", "keep_all", "system_default"),
    "reliability": ("reliable", "best_effort", "system_default"),
    "durability": ("volatile", "transient_local", "system_default"),
    "depth": None,   # an integer, as qos_depth
}


def check_qos_overrides(given: Mapping[str, Any]) -> None:
    """The ``qos_overrides.<topic>.<subscription|publisher>.<policy>`` values among ``given`` (name ->
    value): a policy the nodes let override (:data:`QOS_OVERRIDES`) with one of its values, a depth
    as ``qos_depth``; ParameterError naming the parameter otherwise (rclpy's own error names
    neither the parameter nor the accepted values)."""
    depth = next(s for s in COMMON if s.name == "qos_depth")
    for name, value in given.items():
        if not name.startswith("qos_overrides."):
            continue
        head, _, policy = name.rpartition(".")
        entity = head.rpartition(".")[2].split("_")[0]
        if entity not in ("subscription", "publisher") or policy not in QOS_OVERRIDES:
            raise ParameterError(name, "qos_overrides.<topic>.<subscription|publisher>.<policy> with policy one of "
                                 + ", ".join(QOS_OVERRIDES), value)
        choices = QOS_OVERRIDES[policy]
        if choices is None:
            if isinstance(value, float):   # rclpy types this parameter integer: 10.0 is refused
                raise ParameterError(name, depth.expected(), value)
            ParamSpec(name, "int", None, "", minimum=depth.minimum, maximum=depth.maximum).validate(value)
        elif not isinstance(value, str) or value.lower() not in choices:
            raise ParameterError(name, "one of " + ", ".join(repr(c) for c in choices), value)
