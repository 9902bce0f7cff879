"""The process part of the nodes: start-up errors, the delivery wait at exit, the params-file
check before ROS starts (no ROS context needed)."""
from __future__ import annotations

import pytest

from kf_estimator.errors import KfEstimatorError
from kf_estimator.nodes import runner
from kf_estimator.nodes.errors import StartupError


class UserError(KfEstimatorError):
    pass


def failing(exc: Exception) -> type:
    class Node:
        def __init__(self) -> None:
            raise exc
    return Node


def test_a_user_error_at_start_is_a_startup_error_and_a_bug_keeps_its_type():
    with pytest.raises(StartupError, match="^parameter 'x': expected 1, found 2$"):
        runner.start_node(failing(UserError("parameter 'x': expected 1, found 2")))
    with pytest.raises(ZeroDivisionError):
        runner.start_node(failing(ZeroDivisionError("a bug")))


class FakePublisher:
    def __init__(self, reliable: bool, acked: bool, log: list) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self.qos_profile = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE if reliable
                                      else ReliabilityPolicy.BEST_EFFORT)
        self.acked, self.log = acked, log

    def wait_for_all_acked(self, timeout):
        self.log.append(timeout.nanoseconds)
        return self.acked


class FakeNode:
    def __init__(self, *publishers: FakePublisher) -> None:
        self.publishers = list(publishers)


def test_wait_for_delivery_waits_on_the_reliable_publishers_within_one_deadline():
    log: list = []
    node = FakeNode(FakePublisher(True, True, log), FakePublisher(False, False, log), FakePublisher(True, True, log))
    assert runner.wait_for_delivery(node, 2.0)
    assert len(log) == 2 and 0 < log[1] <= log[0] <= 2_000_000_000   # best effort skipped, time shrinks
    log.clear()
    node = FakeNode(FakePublisher(True, False, log), FakePublisher(True, True, log))
    assert not runner.wait_for_delivery(node, 1.0) and len(log) == 1
    assert runner.wait_for_delivery(FakeNode(FakePublisher(False, False, log)), 0.0)


def test_run_node_refuses_a_bad_params_file_before_ros_starts(tmp_path, capsys, monkeypatch):
    from kf_estimator.nodes.kalman_node import KalmanNode

    monkeypatch.setattr(runner.rclpy, "init", lambda *a, **k: pytest.fail("rclpy.init called"))
    params = tmp_path / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    R: []\n")
    assert runner.run_node(KalmanNode, ["kalman_node", "--ros-args", "--params-file", str(params)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"kalman_node: error: params file {params}: parameter 'R': expected") and err.count("\n") == 1
