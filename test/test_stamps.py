"""Invalid and hostile stamps (issue 20, item 11): the per-topic timelines without ROS, then a node.

nanosec >= 1e9, near-zero stamps far from the timeline, a lone far-future message and any number
of repeats of one far stamp are rejected (``bad_stamp``) without a reset; a topic that really
jumps (two messages of its own on the new timeline) resets once.
"""
from __future__ import annotations

import numpy as np
import pytest
from conftest import Harness, simulate_linsys2, spin_for, spin_until

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.estimators.multirate import run
from kf_estimator.model.model_file import load_model
from kf_estimator.nodes.kalman_node import KalmanNode
from kf_estimator.nodes.timelines import Kind, Timelines

MS = 1_000_000
S = 1000 * MS
T0 = 100 * S
P = 5 * MS
FUTURE_2038 = 2_147_483_647 * S   # 2038-01-19, the last second of a signed 32-bit time_t


def kind(out) -> Kind:
    return out if isinstance(out, Kind) else out.kind


def feed(tl: Timelines, topic: str, stamps) -> list[Kind]:
    return [kind(tl.offer(topic, s, s)) for s in stamps]


def both_topics_on_time(steps: int) -> Timelines:
    """Timelines of /u and /y, each with ``steps`` messages one period apart from T0."""
    tl = Timelines(["/u", "/y"], jump=S)
    for k in range(steps):
        tl.offer("/u", T0 + k * P, k)
        tl.offer("/y", T0 + k * P, k)
    return tl


def test_a_lone_far_stamp_is_held_then_rejected_by_the_next_message_of_its_topic():
    tl = Timelines(["/u", "/y"], jump=S)
    assert feed(tl, "/u", [T0 + k * P for k in range(10)]) == [Kind.ACCEPT] * 10
    out = tl.offer("/u", FUTURE_2038, "lone")
    assert kind(out) is Kind.HELD and len(tl) == 1
    out = tl.offer("/u", T0 + 10 * P, "next")
    assert kind(out) is Kind.ACCEPT and [h.item for _, h in out.dropped] == ["lone"] and len(tl) == 0
    assert tl.newest_of["/u"] == T0 + 10 * P


@pytest.mark.parametrize("repeats", [2, 10])
def test_repeats_of_one_far_stamp_never_confirm_it(repeats):
    """The same far stamp again is no timeline advancing: each repeat replaces the held one."""
    tl = Timelines(["/u"], jump=S)
    feed(tl, "/u", [T0, T0 + P])
    dropped = 0
    for _ in range(repeats):
        out = tl.offer("/u", FUTURE_2038, "far")
        assert kind(out) is Kind.HELD
        dropped += len(out.dropped)
    out = tl.offer("/u", T0 + 2 * P, "back")
    dropped += len(out.dropped)
    assert kind(out) is Kind.ACCEPT and dropped == repeats


def test_a_real_backward_jump_is_confirmed_by_the_second_message_and_costs_one_reset():
    tl = both_topics_on_time(10)
    new = T0 - 50 * S
    assert kind(tl.offer("/u", new, "u0")) is Kind.HELD
    assert kind(tl.offer("/y", new, "y0")) is Kind.HELD
    out = tl.offer("/u", new + P, "u1")
    assert out.kind is Kind.JUMP and out.backward
    assert [item for _, _, item in out.push] == ["u0", "u1", "y0"]    # /y's held message follows the new timeline
    assert len(tl) == 0 and tl.newest_of == {"/u": new + P, "/y": new}
    assert feed(tl, "/y", [new + P]) == [Kind.ACCEPT]


def test_a_confirmed_forward_move_goes_on_without_a_reset():
    """Forward, each topic simply goes on (the reorder buffer resets at the gap, once)."""
    tl = both_topics_on_time(10)
    new = T0 + 50 * S
    assert feed(tl, "/u", [new]) == [Kind.HELD]
    out = tl.offer("/u", new + P, "u1")
    assert out.kind is Kind.ACCEPT and [s for _, s, _ in out.push] == [new, new + P]
    assert feed(tl, "/y", [new]) == [Kind.ACCEPT]          # in line with the timeline's newest stamp


def test_near_zero_stamps_are_rejected_while_the_timeline_is_far_from_them():
    tl = Timelines(["/u"], jump=S)
    assert feed(tl, "/u", [1, 2, 3]) == [Kind.ACCEPT] * 3   # no timeline yet: a clock starting at 0 is one
    tl.restart()
    feed(tl, "/u", [T0])
    assert feed(tl, "/u", [1, 2, 999_999]) == [Kind.REJECT] * 3
    assert feed(tl, "/u", [T0 + P]) == [Kind.ACCEPT]


def test_old_timeline_stragglers_are_late_and_a_topic_that_never_follows_joins_as_it_is():
    tl = both_topics_on_time(300)
    tl.offer("/u", T0 - 50 * S, "u0")
    assert tl.offer("/u", T0 - 50 * S + P, "u1").kind is Kind.JUMP
    assert feed(tl, "/y", [T0 + 300 * P, T0 + 301 * P]) == [Kind.LATE, Kind.LATE]
    # /y goes on on its own clock beyond the straggler bound: held, confirmed, joins (no second reset)
    assert feed(tl, "/y", [T0 + 299 * P + 2 * S, T0 + 300 * P + 2 * S]) == [Kind.HELD, Kind.ACCEPT]


def test_a_topic_that_pauses_longer_than_the_threshold_and_resumes_in_line_has_no_jump():
    tl = Timelines(["/u", "/y"], jump=S)
    for k in range(1000):                      # /y silent from 1 s to 4 s of stamps, /u goes on
        tl.offer("/u", T0 + k * P, k)
        if not 200 <= k < 800:
            assert kind(tl.offer("/y", T0 + k * P, k)) is Kind.ACCEPT, k
    assert len(tl) == 0 and tl.newest_of == {"/u": T0 + 999 * P, "/y": T0 + 999 * P}


class _Stamped:
    """A Harness that can publish any raw stamp (sec, nanosec) on the joint-state topic."""

    @staticmethod
    def joints(h: Harness, sec: int, nanosec: int, value: float) -> None:
        from builtin_interfaces.msg import Time
        from sensor_msgs.msg import JointState

        msg = JointState()
        msg.header.stamp = Time(sec=sec, nanosec=nanosec)
        msg.name, msg.velocity = ["motor"], [float(value)]
        h.pub_y.publish(msg)


def core(u: np.ndarray, y: np.ndarray, model_file) -> np.ndarray:
    return run(build_estimator("kalman", load_model(model_file)), u, y).y_pred[:, 0]


def feed_clean(h: Harness, executor, u: np.ndarray, y: np.ndarray, inject) -> None:
    """Torque and joint state of step k stamped T0 + k P for every row of ``u`` / ``y``; after
    each step ``inject(k)`` publishes extra messages and returns how many; waits (bounded) until
    the node received all of them."""
    sent = 0
    for k in range(len(u)):
        t = T0 + k * P
        h.torque(t, u[k, 0])
        h.joints(t, y[k, 0])
        sent += 2 + inject(k)
        assert spin_until(executor, lambda n=sent: h.node.counters.received >= n, 10.0), h.node.summary()


def test_hostile_stamps_into_a_running_node_cost_no_reset(ros_context, executor):
    """Among 300 clean steps: nanosec = 2^32 - 1 and 1e9, 1 ns stamps, one 2038 message and ten 2038 messages
    on the joint-state topic; every one is rejected as bad_stamp, no time jump, no reset, no output
    stamped far from the data, and the predictions are the core's on the clean data."""
    N = 300
    u, y, _ = simulate_linsys2(N, seed=51)
    h = Harness(ros_context, executor, KalmanNode)
    hostile = {50: [(100, 4_294_967_295)], 60: [(100, 1_000_000_000)], 80: [(0, 1)] * 3, 120: [(2_147_483_647, 0)],
               200: [(2_147_483_647, 0)] * 10}
    try:
        def inject(k: int) -> int:
            for sec, nanosec in hostile.get(k, []):
                _Stamped.joints(h, sec, nanosec, 1e3)
            return len(hostile.get(k, []))

        feed_clean(h, executor, u, y, inject)
        h.node.flush()
        h.wait_predicted(N)
        spin_for(executor, 0.2)
        c = h.node.counters
        n_hostile = sum(len(v) for v in hostile.values())
        assert c.rejected["bad_stamp"] == n_hostile, h.node.summary()
        assert c.time_jumps == 0 and c.resets == 0 and c.late == 0 and c.processed == 2 * N
        stamps = [t for t, _ in h.out["predicted"]]
        assert stamps == [T0 + k * P for k in range(N)]
        np.testing.assert_allclose(h.values("predicted"), core(u, y, h.params["model_file"]), rtol=0, atol=1e-12)
    finally:
        h.close()


def test_a_confirmed_far_future_run_costs_one_reset_each_way(ros_context, executor):
    """Two consecutive 2038 messages (a topic that really went there) then the clean stream: one
    reset forward (confirmed by the second) and one back (confirmed by the next clean torque)."""
    N = 200
    u, y, _ = simulate_linsys2(N, seed=52)
    h = Harness(ros_context, executor, KalmanNode)
    try:
        def inject(k: int) -> int:
            if k != 100:
                return 0
            h.torque(FUTURE_2038, 0.0)
            h.torque(FUTURE_2038 + P, 0.0)
            return 2

        feed_clean(h, executor, u, y, inject)
        h.node.flush()
        c = h.node.counters
        assert c.time_jumps == 2 and c.resets == 2 and c.rejected_total == 0, h.node.summary()
        assert c.late <= 1     # at most the joint state that came while the torque topic was in 2038
        assert c.received == c.processed + c.late + c.rejected_total and len(h.node.buffer) == 0
    finally:
        h.close()


def test_the_whole_timeline_moving_forward_resets_once_and_starts_fresh(ros_context, executor):
    """Both topics go on 50 s later (a paused simulation): one reset, at the gap, and the second
    segment's predictions are a fresh filter's (the core's on that segment alone)."""
    N = 200
    u, y, _ = simulate_linsys2(2 * N, seed=53)
    h = Harness(ros_context, executor, KalmanNode)
    try:
        h.send(u[:N], y[:N])
        h.send(u[N:], y[N:], t0=T0 / 1e9 + 50.0)
        assert spin_until(executor, lambda: h.node.counters.received == 4 * N, 20.0)
        h.node.flush()
        h.wait_predicted(2 * N)
        c = h.node.counters
        assert c.time_jumps == 1 and c.resets == 1 and c.late == 0 and c.processed == 4 * N, h.node.summary()
        stamps = [t for t, _ in h.out["predicted"]]
        assert stamps == [T0 + k * P for k in range(N)] + [T0 + 50 * S + k * P for k in range(N)]
        got = h.values("predicted")
        np.testing.assert_allclose(got[:N], core(u[:N], y[:N], h.params["model_file"]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[N:], core(u[N:], y[N:], h.params["model_file"]), rtol=0, atol=1e-12)
    finally:
        h.close()
