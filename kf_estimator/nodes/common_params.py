"""The parameters every estimator node has (:data:`COMMON`) and their cross-parameter rule (no rclpy)."""
from __future__ import annotations

from typing import Any, Mapping

from .params import ParameterError, ParamSpec

DEFAULT_MODEL = "config/models/robot_arm_demo.yaml"
DEFAULT_INPUTS = ["/robot_arm/motor_torque:wrench.torque.z"]
DEFAULT_OUTPUTS = ["/robot_arm/joint_states:velocity[0]"]

COMMON: tuple[ParamSpec, ...] = (
    ParamSpec("model_file", "string", DEFAULT_MODEL,
              "model file (kf_estimator/model/v1), absolute or relative to the package share folder"),
    ParamSpec("inputs", "string_list", DEFAULT_INPUTS, "input channels TOPIC:FIELD[@world], one per model input"),
    ParamSpec("outputs", "string_list", DEFAULT_OUTPUTS,
              "measured output channels TOPIC:FIELD[@world], one per model output"),
    ParamSpec("topic_types", "string_list", None,
              "explicit topic types TOPIC:pkg/msg/Type, where a channel's first field does not tell the type",
              optional=True),
    ParamSpec("prediction_period", "float", None,
              "prediction period in s (default: the model's Ts; required for a continuous model)",
              optional=True, minimum=0.0, strict=True),
    ParamSpec("correction_every", "int", 1,
              "correct on the steps k with k % N == 0 (N-step predictions in between)", minimum=1),
    ParamSpec("horizon", "int", 0, "steps of the extra forecast on ~/forecast (0: none)", minimum=0),
    ParamSpec("reorder_window", "float", 0.05,
              "s of stamp time a step waits past every topic's newest stamp: the tolerance for stamps out "
              "of order within one topic (data mode)", minimum=0.0),
    ParamSpec("sensor_timeout", "float", 0.5, "s without a measurement before a sensor counts as timed out",
              minimum=0.0, strict=True),
    ParamSpec("time_jump_threshold", "float", 1.0, "backward/forward stamp jump in s that resets the estimator",
              minimum=0.0, strict=True),
    ParamSpec("flush_timeout", "float", 0.5,
              "s of silence (steady clock) after which the reorder buffer is processed (0: never)", minimum=0.0),
    ParamSpec("Q", "float_list", None, "process noise covariance override (diagonal or row-major full)",
              optional=True),
    ParamSpec("R", "float_list", None, "measurement noise covariance override (diagonal or row-major full)",
              optional=True),
    ParamSpec("x0", "float_list", None, "initial state override (n numbers)", optional=True),
    ParamSpec("P0", "float_list", None, "initial covariance override (diagonal or row-major full)", optional=True),
    ParamSpec("qos", "string", "sensor_data", "subscription QoS", choices=("sensor_data", "reliable")),
    ParamSpec("qos_depth", "int", 100, "history depth of the subscriptions and publishers (0: keep all)",
              minimum=0),
    ParamSpec("frame_id", "string", "", "frame_id of published messages (empty: the measurement's)"),
    ParamSpec("mode", "string", "data", "scheduling mode", choices=("data", "timer")),
    ParamSpec("diagnostics_period", "float", 1.0, "s between /diagnostics messages", minimum=0.0, strict=True),
    ParamSpec("mahalanobis_gate", "float", 0.0,
              "skip a measured entry whose squared Mahalanobis distance e^2 / S exceeds this (chi-square, "
              "1 dof: 25 = 5 sigma, 5.7e-7 of good entries); 0: no gating", minimum=0.0),
)


def check_common(values: Mapping[str, Any]) -> None:
    """The rules between common parameters (validated values); raises ParameterError."""
    if values["time_jump_threshold"] <= values["reorder_window"]:
        raise ParameterError("time_jump_threshold", f"a number > reorder_window ({values['reorder_window']:g})",
                             values["time_jump_threshold"])
