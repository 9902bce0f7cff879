"""What a node reports and how it survives its own callbacks (issue 20, items 3, 5, 9, 10, 13).

Rates never divide by zero and the diagnostics timer cannot kill the node; a huge input
frame_id is not copied into the outputs (a configured frame_id wins); total silence of the
inputs is a WARN naming every topic; a ~/reset whose reset fails is still answered; another
node with the same name is warned about; the final measurement delayed past flush_timeout at
the end of the data is still used.
"""
from __future__ import annotations

import numpy as np
from conftest import JOINTS, TORQUE, Harness, simulate_linsys2, spin_for, spin_until, stamp_of

from kf_estimator.estimators.base import HealthCounters
from kf_estimator.nodes import diagnostics
from kf_estimator.nodes.diagnostics import Counters, NISWindow, RateMeter, StepTimer, status_values
from kf_estimator.nodes.intake import MAX_FRAME_ID
from kf_estimator.nodes.kalman_node import KalmanNode

T0 = 100_000_000_000
P = 5_000_000


def test_rates_of_a_zero_interval_are_finite_figures_not_a_division_by_zero(monkeypatch):
    meter = RateMeter()
    monkeypatch.setattr(diagnostics, "_monotonic", lambda: 7.0)
    monkeypatch.setattr(diagnostics.time, "monotonic", lambda: 7.0)
    for _ in range(5):                       # every step on one tick of the clock
        meter.tick()
    assert meter.rate() == 0.0
    v = status_values(Counters(), StepTimer(), meter, NISWindow(), HealthCounters(), 0, 0, [])
    assert v["prediction_rate_hz"] == "inf" and v["achieved_rate_hz"] == "0.000"


def _level(status) -> int:
    return int.from_bytes(status.level, "little") if isinstance(status.level, bytes) else int(status.level)


class _Statuses:
    def __init__(self, h: Harness) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        self.items: list = []
        name = f"/{h.node.get_name()}"
        h.tester.create_subscription(DiagnosticArray, "/diagnostics", lambda m: self.items.extend(
            s for s in m.status if s.name.startswith(name)), 50)

    def wait(self, h: Harness, text: str, timeout: float = 5.0):
        """Publish a status now and return the first one whose message contains ``text``."""
        h.node.publish_diagnostics()
        assert spin_until(h.executor, lambda: any(text in s.message for s in self.items), timeout), \
            [s.message for s in self.items[-3:]]
        return next(s for s in self.items if text in s.message)


def test_a_failing_diagnostics_timer_is_counted_not_fatal(ros_context, executor):
    h = Harness(ros_context, executor, KalmanNode, diagnostics_period=0.05)
    try:
        def broken():
            raise ZeroDivisionError("float division by zero")
        h.node.diagnostic_values = broken
        spin_for(executor, 0.3)               # the timer fires several times; spin_once must not raise
        assert h.node.counters.callback_errors >= 2
    finally:
        h.close()


def _joint_state(t_ns: int, value: float, frame_id: str):
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.stamp = stamp_of(t_ns)
    msg.header.frame_id = frame_id
    msg.name, msg.velocity = ["motor"], [value]
    return msg


def _frames(h: Harness) -> list[str]:
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    frames: list[str] = []
    h.tester.create_subscription(JointState, f"/{h.node.get_name()}/predicted/joint_states_velocity_0",
                                 lambda m: frames.append(m.header.frame_id),
                                 QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
    spin_for(h.executor, 0.5)
    return frames


def test_a_huge_frame_id_is_not_copied_into_the_outputs(ros_context, executor):
    h = Harness(ros_context, executor, KalmanNode)
    try:
        frames = _frames(h)
        for k in range(40):
            h.torque(T0 + k * P, 0.01)
            h.pub_y.publish(_joint_state(T0 + k * P, 0.1, "x" * 100_000 if k < 20 else "arm"))
            executor.spin_once(timeout_sec=0.0)
        assert spin_until(executor, lambda: h.node.counters.received == 80, 10.0), h.node.summary()
        h.node.flush()
        assert spin_until(executor, lambda: len(frames) == 40, 10.0), len(frames)
        assert max(len(f) for f in frames) <= MAX_FRAME_ID and frames[-1] == "arm"
        assert h.node.counters.processed == 80
        assert h.node.diagnostic_values()["long_frame_ids"] == "20"
    finally:
        h.close()


def test_a_configured_frame_id_wins(ros_context, executor):
    h = Harness(ros_context, executor, KalmanNode, frame_id="base")
    try:
        frames = _frames(h)
        for k in range(10):
            h.torque(T0 + k * P, 0.01)
            h.pub_y.publish(_joint_state(T0 + k * P, 0.1, "x" * 100_000))
        assert spin_until(executor, lambda: h.node.counters.received == 20, 10.0), h.node.summary()
        h.node.flush()
        assert spin_until(executor, lambda: len(frames) == 10, 10.0), len(frames)
        assert set(frames) == {"base"}
    finally:
        h.close()


def test_silence_of_every_input_is_a_warning_naming_every_topic(ros_context, executor):
    h = Harness(ros_context, executor, KalmanNode, sensor_timeout=0.3)
    log = _Statuses(h)
    try:
        spin_for(executor, 0.4)
        first = log.wait(h, "no input")
        assert _level(first) == 1 and "nothing received yet" in first.message
        assert TORQUE in first.message and JOINTS in first.message
        assert {kv.key: kv.value for kv in first.values}["silent"] == f"{TORQUE},{JOINTS}"
        u, y, _ = simulate_linsys2(100, seed=71)
        h.send(u, y)
        h.wait_predicted(95)
        spin_for(executor, 0.5)               # both topics silent again
        again = log.wait(h, "every input topic is silent")
        assert _level(again) == 1 and TORQUE in again.message and JOINTS in again.message
        for k in range(100, 200):             # the torque alone goes on
            h.torque(T0 + k * P, 0.01)
            spin_for(executor, 0.005)
        one = log.wait(h, "silent input topic(s)")
        assert JOINTS in one.message and TORQUE not in one.message.split("silent input topic(s)")[1]
    finally:
        h.close()


def test_a_reset_that_fails_is_still_answered(ros_context, executor):
    from std_srvs.srv import Trigger

    h = Harness(ros_context, executor, KalmanNode)
    client = h.tester.create_client(Trigger, f"/{h.node.get_name()}/reset")
    try:
        assert spin_until(executor, client.service_is_ready, 10.0)

        def broken(timelines: bool = True) -> None:
            raise RuntimeError("reset broke")
        h.node.restart = broken
        future = client.call_async(Trigger.Request())
        assert spin_until(executor, future.done, 10.0), "~/reset not answered"
        assert future.result().success is False and "reset broke" in future.result().message
        assert h.node.counters.callback_errors == 1
    finally:
        h.tester.destroy_client(client)
        h.close()


def test_resets_during_data_flow_are_all_answered(ros_context, executor):
    from std_srvs.srv import Trigger

    u, y, _ = simulate_linsys2(400, seed=72)
    h = Harness(ros_context, executor, KalmanNode)
    client = h.tester.create_client(Trigger, f"/{h.node.get_name()}/reset")
    try:
        assert spin_until(executor, client.service_is_ready, 10.0)
        futures = []
        for k in range(400):
            h.torque(T0 + k * P, u[k, 0])
            h.joints(T0 + k * P, y[k, 0])
            if k % 4 == 0:                    # 100 calls, up to 100 outstanding
                futures.append(client.call_async(Trigger.Request()))
        assert spin_until(executor, lambda: all(f.done() for f in futures), 30.0), \
            f"{sum(not f.done() for f in futures)} of {len(futures)} resets not answered"
        assert all(f.result().success for f in futures) and h.node.counters.resets == len(futures)
    finally:
        h.tester.destroy_client(client)
        h.close()


def test_another_node_with_the_same_name_is_warned_about(ros_context, executor):
    from diagnostic_msgs.msg import DiagnosticArray

    h = Harness(ros_context, executor, KalmanNode)
    twin = KalmanNode(context=ros_context)
    executor.add_node(twin)
    statuses: list = []
    h.tester.create_subscription(DiagnosticArray, "/diagnostics", lambda m: statuses.extend(m.status), 50)
    try:
        assert spin_until(executor, lambda: h.node.name_clash.others >= 1 and twin.name_clash.others >= 1, 10.0)
        h.node.publish_diagnostics()
        assert spin_until(executor, lambda: any("other node(s) named /kalman_node" in s.message for s in statuses), 5.0)
    finally:
        executor.remove_node(twin)
        twin.destroy_node()
        h.close()


def test_the_clash_is_cleared_when_the_other_node_stops(ros_context, executor):
    # a name of its own: earlier tests' /kalman_node can stay in this process's graph
    name = "kalman_twin_stops"
    h = Harness(ros_context, executor, KalmanNode, node_name=name)
    twin = KalmanNode(context=ros_context, node_name=name)
    executor.add_node(twin)
    try:
        assert spin_until(executor, lambda: h.node.name_clash.others == 1, 10.0)
        executor.remove_node(twin)
        twin.destroy_node()
        twin = None
        # two looks in a row without it
        assert spin_until(executor, lambda: h.node.name_clash.others == 0, 10.0)
        assert h.node.name_clash.notes() == []
    finally:
        if twin is not None:
            executor.remove_node(twin)
            twin.destroy_node()
        h.close()


def test_a_node_alone_under_its_name_does_not_warn(ros_context, executor):
    # a name of its own: the twin test's /kalman_node can stay in the graph until its participant has left
    h = Harness(ros_context, executor, KalmanNode, node_name="kalman_alone")
    try:
        spin_for(executor, 1.2)
        assert h.node.name_clash.others == 0 and h.node.name_clash.notes() == []
    finally:
        h.close()


def test_the_final_measurement_delayed_past_flush_timeout_is_used(ros_context, executor):
    """The data end; the last joint state comes 0.4 s after the last torque (flush_timeout 0.2 s):
    it is processed on its step, not late, and the predictions are those of in-order delivery."""
    from kf_estimator.estimators.factory import build_estimator
    from kf_estimator.estimators.multirate import run
    from kf_estimator.model.model_file import load_model

    N = 100
    u, y, _ = simulate_linsys2(N, seed=73)
    h = Harness(ros_context, executor, KalmanNode)
    try:
        order = [(i, k) for k in range(N) for i in (0, 1)]
        h.send(u, y, order=order[:-1])
        assert spin_until(executor, lambda: h.node.counters.received == 2 * N - 1, 10.0)
        spin_for(executor, 0.4)
        h.joints(T0 + (N - 1) * P, y[N - 1, 0])
        h.wait_predicted(N)
        spin_for(executor, 0.1)
        c = h.node.counters
        assert c.late == 0 and c.processed == 2 * N, h.node.summary()
        want = run(build_estimator("kalman", load_model(h.params["model_file"])), u, y).y_pred[:, 0]
        np.testing.assert_allclose(h.values("predicted"), want, rtol=0, atol=1e-12)
        assert len(h.out["innovation"]) == N
    finally:
        h.close()


class _GraphStub:
    """A node stand-in whose graph answers are scripted (one list of names per look)."""

    def __init__(self, looks: list[list[tuple[str, str]]]) -> None:
        self.looks, self.warnings, self.infos, self.timer_cancelled = list(looks), [], [], False
        stub = self

        class _Timer:
            def cancel(self) -> None:
                stub.timer_cancelled = True

        class _Logger:
            def warning(self, msg: str) -> None:
                stub.warnings.append(msg)

            def info(self, msg: str) -> None:
                stub.infos.append(msg)

        self._timer, self._logger = _Timer(), _Logger()

    def create_timer(self, _period: float, _callback) -> object:
        return self._timer

    def get_name(self) -> str:
        return "kalman_node"

    def get_namespace(self) -> str:
        return "/"

    def get_fully_qualified_name(self) -> str:
        return "/kalman_node"

    def get_node_names_and_namespaces(self) -> list[tuple[str, str]]:
        return self.looks.pop(0) if self.looks else [("kalman_node", "/")]

    def get_logger(self) -> object:
        return self._logger


def test_name_clash_needs_two_consecutive_looks():
    """A stopped node's ghost seen in one look only (a restart under the same name) is not a clash;
    a twin seen in two looks in a row is, warned once."""
    from kf_estimator.nodes.intake import NameClash

    me, twin = ("kalman_node", "/"), ("kalman_node", "/")
    ghost = _GraphStub([[me, twin], [me], [me], [me], [me], [me], [me]])
    clash = NameClash(ghost)
    for _ in range(7):
        clash.check()
    assert clash.others == 0 and clash.notes() == [] and ghost.warnings == [] and ghost.timer_cancelled
    real = _GraphStub([[me], [me, twin], [me, twin]])
    clash = NameClash(real)
    for _ in range(3):
        clash.check()
    assert clash.others == 1 and len(real.warnings) == 1
    assert clash.notes() == ["1 other node(s) named /kalman_node in the graph"]


def test_a_standing_name_clash_is_cleared_when_two_looks_no_longer_see_it():
    """The twin seen past the start-up looks keeps the timer going; one look without it (a graph
    answer in between) clears nothing, two in a row clear it, said once, and the timer stops."""
    from kf_estimator.nodes.intake import NameClash

    me, twin = ("kalman_node", "/"), ("kalman_node", "/")
    looks = [[me, twin]] * 10 + [[me], [me, twin], [me], [me]]
    stub = _GraphStub(looks)
    clash = NameClash(stub)
    for _ in range(10):
        clash.check()
    assert clash.others == 1 and len(stub.warnings) == 1 and not stub.timer_cancelled   # past CHECK_FOR
    for _ in range(2):
        clash.check()
    assert clash.others == 1 and stub.infos == [] and not stub.timer_cancelled
    clash.check()
    assert clash.others == 1 and not stub.timer_cancelled
    clash.check()
    assert clash.others == 0 and clash.notes() == [] and stub.timer_cancelled
    assert stub.infos == ["no other node named /kalman_node in the graph any more"] and len(stub.warnings) == 1
