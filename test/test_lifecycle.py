"""``managed: true``: the node is a lifecycle node driven through its own lifecycle_msgs services
(ChangeState, GetState) from another node; own Context, isolated domain, bounded waits."""
from __future__ import annotations

import pytest
from conftest import LINSYS2, Proc, call_service, simulate_linsys2, spin_for, spin_until

rclpy = pytest.importorskip("rclpy")
lifecycle_msgs = pytest.importorskip("lifecycle_msgs")


class Driver:
    """A managed kalman_node plus a peer node with ChangeState / GetState clients and the arm publishers."""

    def __init__(self, ctx, executor, **params) -> None:
        from geometry_msgs.msg import WrenchStamped
        from lifecycle_msgs.srv import ChangeState, GetState
        from rclpy.parameter import Parameter
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState

        from kf_estimator.nodes.kalman_node import KalmanNode

        values = {"managed": True, "model_file": str(LINSYS2), "qos": "reliable", "qos_depth": 0,
                  "flush_timeout": 0.2, **params}
        self.executor = executor
        self.node = KalmanNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
        self.peer = rclpy.create_node("lifecycle_peer", context=ctx)
        executor.add_node(self.node)
        executor.add_node(self.peer)
        self.change = self.peer.create_client(ChangeState, "/kalman_node/change_state")
        self.get = self.peer.create_client(GetState, "/kalman_node/get_state")
        assert spin_until(executor, lambda: self.change.service_is_ready() and self.get.service_is_ready(), 10.0)
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_u = self.peer.create_publisher(WrenchStamped, "/robot_arm/motor_torque", qos)
        self.pub_y = self.peer.create_publisher(JointState, "/robot_arm/joint_states", qos)
        self.predicted: list = []
        self.peer.create_subscription(JointState, "/kalman_node/predicted/joint_states_velocity_0",
                                      self.predicted.append, qos)

    def matched(self) -> bool:
        """The node's subscriptions and the arm publishers matched (counted on the node's own
        subscriptions: a node of an earlier test in this process may linger on the graph)."""
        subs = self.node.input_subscriptions
        return len(subs) == 2 and all(s.get_publisher_count() >= 1 for s in subs) \
            and self.pub_u.get_subscription_count() >= 1 and self.pub_y.get_subscription_count() >= 1

    def own_topics(self) -> set[str]:
        """The topics the node itself publishes or subscribes now."""
        return {p.topic_name for p in self.node.publishers} | {s.topic_name for s in self.node.subscriptions}

    def state(self) -> str:
        from lifecycle_msgs.srv import GetState

        return call_service(self.executor, self.get, GetState.Request()).current_state.label

    def transition(self, label: str) -> bool:
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        request = ChangeState.Request(transition=Transition(label=label))
        return call_service(self.executor, self.change, request).success

    def feed(self, n: int, t0: float) -> None:
        from conftest import stamp_of
        from geometry_msgs.msg import WrenchStamped
        from sensor_msgs.msg import JointState

        u, y, _ = simulate_linsys2(n, seed=4)
        for k in range(n):
            t = int(t0 * 1e9) + k * 5_000_000
            mu = WrenchStamped()
            mu.header.stamp = stamp_of(t)
            mu.wrench.torque.z = float(u[k, 0])
            my = JointState(name=["motor"], velocity=[float(y[k, 0])])
            my.header.stamp = stamp_of(t)
            self.pub_u.publish(mu)
            self.pub_y.publish(my)
            if k % 50 == 0:
                self.executor.spin_once(timeout_sec=0.0)
        spin_for(self.executor, 0.5)

    def close(self) -> None:
        for n in (self.node, self.peer):
            self.executor.remove_node(n)
            n.destroy_node()


@pytest.fixture(params=["single_threaded", "events"])
def driver(request, ros_context):
    """The runner's two executors: entities made by a transition must join the spinning one."""
    from kf_estimator.nodes.executor import ExecutorChoiceError, make_executor

    try:
        executor, _ = make_executor(ros_context, request.param)
    except ExecutorChoiceError as exc:
        pytest.skip(str(exc))
    d = Driver(ros_context, executor)
    try:
        yield d
    finally:
        d.close()
        executor.shutdown(timeout_sec=1.0)


def test_transitions_in_order_step_only_while_active(driver):
    d = driver
    assert d.state() == "unconfigured" and not d.node.configured
    predicted, joints = "/kalman_node/predicted/joint_states_velocity_0", "/robot_arm/joint_states"
    assert predicted not in d.own_topics() and joints not in d.own_topics()
    assert d.transition("configure") and d.state() == "inactive"
    assert d.node.estimator is not None and predicted in d.own_topics() and joints not in d.own_topics()
    assert d.transition("activate") and d.state() == "active"
    assert spin_until(d.executor, lambda: d.matched() and d.node.pub_predicted[0].get_subscription_count() >= 1, 10.0)
    d.feed(100, t0=100.0)
    assert spin_until(d.executor, lambda: d.node.counters.steps >= 100, 10.0), d.node.summary()
    steps, x = d.node.counters.steps, d.node.estimator.x.copy()

    assert d.transition("deactivate") and d.state() == "inactive"
    d.feed(50, t0=101.0)                                   # nobody listens: nothing steps
    assert d.node.counters.steps == steps and d.node.counters.received == 200
    assert (d.node.estimator.x == x).all()                 # the state is kept
    assert d.transition("activate") and d.state() == "active"
    assert spin_until(d.executor, d.matched, 10.0)
    d.feed(60, t0=102.0)
    assert spin_until(d.executor, lambda: d.node.counters.steps >= steps + 55, 10.0), d.node.summary()
    assert d.node.counters.resets == 0                     # the new timeline started without a reset

    assert d.transition("deactivate") and d.transition("cleanup") and d.state() == "unconfigured"
    assert d.node.estimator is None and not d.node.configured
    assert predicted not in d.own_topics() and joints not in d.own_topics()
    assert d.transition("shutdown") and d.state() == "finalized"


def test_out_of_order_transitions_are_refused_and_the_state_stays(driver):
    d = driver
    assert not d.transition("activate") and d.state() == "unconfigured"
    assert not d.transition("deactivate") and d.state() == "unconfigured"
    assert d.transition("configure") and not d.transition("configure") and d.state() == "inactive"
    assert not d.transition("cleanup_typo") and d.state() == "inactive"
    assert d.transition("activate") and not d.transition("cleanup") and d.state() == "active"
    assert d.transition("shutdown") and d.state() == "finalized"
    assert not d.transition("configure") and d.state() == "finalized"


def test_a_configure_that_fails_returns_failure_and_the_node_stays_usable(ros_context, executor, tmp_path):
    from rclpy.parameter import Parameter

    d = Driver(ros_context, executor, model_file=str(tmp_path / "missing.yaml"))
    try:
        assert not d.transition("configure") and d.state() == "unconfigured" and not d.node.configured
        # a model_file that does not load is refused even before configure; a good one is taken
        refused = d.node.set_parameters([Parameter("model_file", value=str(tmp_path / "other.yaml"))])[0]
        assert not refused.successful and "other.yaml: no such file" in refused.reason
        assert d.node.set_parameters([Parameter("model_file", value=str(LINSYS2.parent / "seed000_bj_ss.yaml"))]
                                     )[0].successful
        assert d.transition("configure") and d.state() == "inactive" and d.node.model.n == 8
    finally:
        d.close()


def test_a_managed_console_script_waits_unconfigured_and_shuts_down_on_sigint():
    # Proc's reader threads keep the wait bounded while the child is alive and silent
    proc = Proc("kf_estimator.nodes.kalman_node", "--ros-args", "-p", "managed:=true")
    try:
        assert proc.wait_line("spinning", 30.0), proc.text()
        spun = next((i for i, ln in enumerate(proc.err) if "spinning" in ln), None)
        assert spun is not None, f"'spinning' not on stderr: {proc.text()}"
        lines = proc.err[:spun + 1]
        assert any("managed node, unconfigured" in ln for ln in lines), lines
        returncode = proc.stop(30.0)   # SIGINT; killed (-9) if not ended within 30 s
        proc.text()                    # the reader threads have read everything
        rest = "\n".join(proc.err[spun + 1:])
    finally:
        if proc.p.poll() is None:
            proc.p.kill()
            proc.p.wait(5)
    assert returncode == 0, rest
    assert "not configured (managed node)" in rest and "shutdown: done" in rest and "Traceback" not in rest, rest


def test_cleanup_drops_the_retyped_publishers_and_the_name_clash_timer_and_keeps_the_nodes_own(ros_context, executor):
    d = Driver(ros_context, executor)
    try:
        predicted = "/kalman_node/predicted/joint_states_velocity_0"
        unconfigured = d.own_topics()
        assert "/parameter_events" in unconfigured
        assert d.transition("configure") and predicted in d.own_topics()
        d.node.outputs.retype(d.node.groups["/robot_arm/joint_states"])   # what a type from the graph does
        assert predicted in d.own_topics()
        clash = d.node.name_clash._timer
        assert clash in list(d.node.timers)
        assert d.transition("cleanup") and d.state() == "unconfigured"
        assert d.own_topics() == unconfigured and clash not in list(d.node.timers)
        assert d.transition("configure") and predicted in d.own_topics()
    finally:
        d.close()
