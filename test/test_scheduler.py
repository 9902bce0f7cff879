"""The rclpy-free time ordering of the nodes: grid rule, reorder buffer, late and jump detection."""
from __future__ import annotations

import random

import pytest

from kf_estimator.nodes.scheduler import (
    INPUT,
    MEASUREMENT,
    Grid,
    InputHold,
    ReorderBuffer,
    SensorWatch,
    Verdict,
    seconds_to_ns,
)

MS = 1_000_000
P = 5 * MS          # 5 ms period
T0 = 100_000 * MS   # 100 s


def test_grid_nearest_step_ties_to_later():
    g = Grid(T0, P)
    assert g.step_of(T0) == 0
    assert g.step_of(T0 + 2 * MS) == 0           # 2 ms after step 0: nearest is 0
    assert g.step_of(T0 + 2_500_000) == 1        # exactly half way: later step
    assert g.step_of(T0 + 3 * MS) == 1
    assert g.step_of(T0 - 2 * MS) == 0
    assert g.time_of(7) == T0 + 35 * MS
    assert g.last_closed(T0 + 7_499_999) == 0    # stamps up to 7.4999 ms may still fall on step 1
    assert g.last_closed(T0 + 7_500_000) == 1


def test_release_waits_for_the_window_and_orders_by_stamp():
    buf = ReorderBuffer(P, window=20 * MS, jump=1000 * MS)
    assert buf.push(T0 + 5 * MS, MEASUREMENT, "y1") is Verdict.BUFFERED
    assert buf.push(T0, INPUT, "u0") is Verdict.BUFFERED
    assert buf.push(T0, MEASUREMENT, "y0") is Verdict.BUFFERED
    assert buf.push(T0 + 5 * MS, INPUT, "u1") is Verdict.BUFFERED
    assert buf.release() == []                   # nothing is 20 ms old yet
    buf.push(T0 + 30 * MS, INPUT, "u6")
    steps = buf.release()                        # watermark 10 ms: steps 0 and 1 are closed
    assert [s.k for s in steps] == [0, 1]
    assert [i.payload for i in steps[0].items] == ["u0", "y0"]
    assert [i.payload for i in steps[1].items] == ["u1", "y1"]   # input before measurement
    assert steps[1].t == T0 + 5 * MS
    rest = buf.release(flush=True)               # flush: empty steps 2..5 and step 6
    assert [s.k for s in rest] == [2, 3, 4, 5, 6]
    assert [len(s.items) for s in rest] == [0, 0, 0, 0, 1]
    assert len(buf) == 0


def test_late_message_is_reported_not_buffered():
    buf = ReorderBuffer(P, window=0, jump=1000 * MS)
    for k in range(4):
        buf.push(T0 + k * P, INPUT, k)
    done = buf.release()
    assert [s.k for s in done] == [0, 1, 2]
    assert buf.push(T0 + P, MEASUREMENT, "old") is Verdict.LATE
    assert buf.push(T0 + 2 * P + 2 * MS, MEASUREMENT, "on step 2") is Verdict.LATE
    assert buf.push(T0 + 3 * P, MEASUREMENT, "on step 3") is Verdict.BUFFERED


def test_a_gap_longer_than_jump_stops_the_release_and_regrid_starts_a_new_grid():
    buf = ReorderBuffer(P, window=10 * MS, jump=500 * MS)
    buf.push(T0, INPUT, 0)
    buf.push(T0 + 5 * MS, INPUT, 1)
    buf.push(T0 + 10_000 * MS, INPUT, "after the gap")
    steps = buf.release(flush=True)                 # not 2,001 steps: the gap is not released step by step
    assert [s.k for s in steps] == [0, 1] and buf.gap == T0 + 10_000 * MS and len(buf) == 1
    buf.regrid()
    rest = buf.release(flush=True)
    assert [(s.k, s.t, [i.payload for i in s.items]) for s in rest] == [(0, T0 + 10_000 * MS, ["after the gap"])]
    assert buf.gap is None


def test_delivered_release_stops_at_the_lagging_topic():
    buf = ReorderBuffer(P, window=20 * MS, jump=1000 * MS, topics=["/u", "/y"])
    for k in range(10):
        buf.push(T0 + k * P, INPUT, ("u", k), "/u")
        if k < 9:
            buf.push(T0 + k * P, MEASUREMENT, ("y", k), "/y")
    assert [s.k for s in buf.release(delivered=True)] == list(range(9))    # step 9 waits for /y
    assert buf.push(T0 + 9 * P, MEASUREMENT, ("y", 9), "/y") is Verdict.BUFFERED
    assert [[i.payload for i in s.items] for s in buf.release(flush=True)] == [[("u", 9), ("y", 9)]]
    assert [s.k for s in buf.release(delivered=True, silent=["/y"])] == []


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shuffled_arrival_within_window_gives_the_in_order_steps(seed):
    """Any arrival order whose displacement stays inside the window releases the same steps."""
    items = [(T0 + k * P, rank, (k, rank)) for k in range(200) for rank in (INPUT, MEASUREMENT)]
    rng = random.Random(seed)
    shuffled = list(items)
    for i in range(0, len(shuffled), 6):         # shuffle blocks of 3 steps (15 ms < 20 ms window)
        block = shuffled[i:i + 6]
        rng.shuffle(block)
        shuffled[i:i + 6] = block

    def run(order):
        buf = ReorderBuffer(P, window=20 * MS, jump=1000 * MS)
        out = []
        for stamp, rank, payload in order:
            assert buf.push(stamp, rank, payload) is Verdict.BUFFERED
            out += [(s.k, [i.payload for i in s.items]) for s in buf.release()]
        out += [(s.k, [i.payload for i in s.items]) for s in buf.release(flush=True)]
        return out

    reference = run(items)
    assert reference == [(k, [(k, INPUT), (k, MEASUREMENT)]) for k in range(200)]
    assert run(shuffled) == reference


def test_capacity_bounds_the_buffer():
    buf = ReorderBuffer(P, window=10_000 * MS, jump=100_000 * MS, capacity=10)
    released = []
    for k in range(50):
        buf.push(T0 + k * P, INPUT, k)
        released += buf.release()
        assert len(buf) <= 10
    assert [s.k for s in released] == list(range(len(released)))


def test_window_and_jump_validation():
    with pytest.raises(ValueError, match="must exceed the reorder window"):
        ReorderBuffer(P, window=100 * MS, jump=100 * MS)
    with pytest.raises(ValueError, match="prediction period"):
        Grid(0, 0)


def test_hold_and_sensor_watch():
    hold = InputHold(2)
    assert hold.values == [0.0, 0.0]
    hold.update(1, 3.5)
    assert hold.values == [0.0, 3.5] and hold.seen == [False, True]
    watch = SensorWatch(["/a", "/b"], timeout=seconds_to_ns(0.1))
    assert watch.timed_out(T0) == []
    watch.seen("/a", T0 + 50 * MS)
    assert watch.timed_out(T0 + 101 * MS) == ["/b"]
    assert watch.timed_out(T0 + 151 * MS) == ["/a", "/b"]


def test_scheduler_params_and_diagnostics_do_not_import_rclpy():
    import subprocess
    import sys

    code = ("import sys, kf_estimator.nodes.scheduler, kf_estimator.nodes.timelines, kf_estimator.nodes.params, "
            "kf_estimator.nodes.diagnostics, "
            "kf_estimator.nodes.common_params, kf_estimator.nodes.params_file; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rcl_interfaces')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr


def test_parameter_validation_names_the_parameter():
    from kf_estimator.nodes.params import ParameterError, ParamSpec, matrix_param

    spec = ParamSpec("reorder_window", "float", 0.05, "s", minimum=0.0)
    assert spec.validate(1) == 1.0 and isinstance(spec.validate(1), float)
    with pytest.raises(ParameterError, match=r"parameter 'reorder_window': expected a number >= 0, found double -0.5"):
        spec.validate(-0.5)
    with pytest.raises(ParameterError, match=r"found bool true"):
        spec.validate(True)
    lst = ParamSpec("inputs", "string_list", [], "channels")
    with pytest.raises(ParameterError, match=r"expected a list of strings, found integer/string array of 2"):
        lst.validate(["/a:data", 3])
    assert matrix_param("Q", [1, 2], [2]) == [1.0, 2.0]
    assert matrix_param("Q", [1, 0, 0, 2], [2]) == [[1.0, 0.0], [0.0, 2.0]]
    with pytest.raises(ParameterError, match=r"2 numbers \(diagonal\) or 4 \(2 x 2, row-major\)"):
        matrix_param("Q", [1, 2, 3], [2])


def test_per_topic_watermark_makes_release_independent_of_cross_topic_skew():
    """Two topics, the second delivered entirely after the first (skew 1 s >> window 20 ms): the
    same steps as in-order arrival; a silent topic stops holding steps back when named."""
    items = {"/u": [(T0 + k * P, INPUT, ("u", k)) for k in range(200)],
             "/y": [(T0 + k * P, MEASUREMENT, ("y", k)) for k in range(200)]}

    def run(order):
        buf = ReorderBuffer(P, window=20 * MS, jump=10_000 * MS, topics=["/u", "/y"])
        out = []
        for topic, (stamp, rank, payload) in order:
            assert buf.push(stamp, rank, payload, topic) is Verdict.BUFFERED
            out += [(s.k, [i.payload for i in s.items]) for s in buf.release()]
        return out + [(s.k, [i.payload for i in s.items]) for s in buf.release(flush=True)]

    in_order = [(t, items[t][k]) for k in range(200) for t in ("/u", "/y")]
    skewed = [("/u", x) for x in items["/u"]] + [("/y", x) for x in items["/y"]]
    reference = run(in_order)
    assert reference == [(k, [("u", k), ("y", k)]) for k in range(200)]
    assert run(skewed) == reference
    buf = ReorderBuffer(P, window=0, jump=10_000 * MS, topics=["/u", "/y"])
    for stamp, rank, payload in items["/u"][:10]:
        buf.push(stamp, rank, payload, "/u")
    assert buf.release() == []                      # /y has not delivered: everything waits
    assert [s.k for s in buf.release(silent=["/y"])] == list(range(9))
