"""Fuzzed messages into every estimator node, in-process on real rclpy (issue 8).

About 1,000 messages per input topic (torque and joint states) per node with NaN, Inf, huge
values, empty and wrong-length arrays and zero, late, duplicated and far-future stamps, then as
many garbage messages per output topic from a foreign node (:mod:`fuzz_cases`;
``bench/fuzz_nodes.py`` sends 10,000 per topic). The node never dies; every message is
accounted for exactly (received = processed + late + rejected, by reason, after a flush), the
/diagnostics values say the same, every step is published, and after the storm a clean
segment gives exactly the predictions of a fresh copy of the node's estimator (the core).
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import Harness, spin_until
from fuzz_cases import REASONS, fuzz, fuzz_outputs, output_topics, recover

from kf_estimator.nodes.armax_rls_node import ArmaxRlsNode
from kf_estimator.nodes.ekf_node import EKFNode
from kf_estimator.nodes.kalman_node import KalmanNode
from kf_estimator.nodes.pf_node import PFNode
from kf_estimator.nodes.ukf_node import UKFNode

PER_TOPIC = 1000
NODES = [
    (KalmanNode, {}),
    (EKFNode, {}),
    (UKFNode, {}),
    (PFNode, {"particles": 100, "seed": 3}),
    (ArmaxRlsNode, {"model_file": "", "orders": [2.0, 2.0, 2.0, 1.0], "prediction_period": 0.005}),
]


def run_fuzz(ctx, executor, node_cls, params, per_topic: int, seed: int = 0):
    """Fuzz one node and check every guarantee; returns (log, node counters, messages sent per output topic)."""
    h = Harness(ctx, executor, node_cls, flush_timeout=0.0, **params)
    try:
        oracle = copy.deepcopy(h.node.estimator)
        readers = {t: g.decoder.kind for t, g in h.node.groups.items()}
        log = fuzz(h, per_topic, seed=seed)
        node = h.node
        assert {t: g.decoder.kind for t, g in node.groups.items()} == readers   # malformed bytes change no reader
        assert spin_until(executor, lambda: node.counters.received >= log.sent, 60.0), \
            f"{node.counters.received} of {log.sent} received; {node.summary()}"
        node.flush()
        c, want = node.counters, log.expected()
        assert c.received == log.sent
        assert len(node.buffer) == 0
        assert c.rejected == {r: want[r] for r in REASONS}, log.variants
        assert c.late == want["late"]
        assert c.processed == want["processed"]
        assert c.processed + c.late + c.rejected_total == log.sent            # sent = processed + rejected
        assert c.superseded == want["superseded"]
        assert c.time_jumps == want["time_jumps"]
        # /diagnostics says the same, by reason
        node.publish_diagnostics()
        assert spin_until(executor, lambda: h.diagnostics.get("received") == str(log.sent), 10.0), h.diagnostics
        d = h.diagnostics
        for reason in REASONS:
            assert d[f"rejected_{reason}"] == str(want[reason])
        assert d["late"] == str(want["late"]) and d["processed"] == str(want["processed"])
        assert d["rejected"] == str(c.rejected_total) and d["time_jumps"] == str(want["time_jumps"])
        # the node kept publishing: one prediction per step, none lost
        assert spin_until(executor, lambda: len(h.out["predicted"]) >= c.steps, 20.0)
        assert len(h.out["predicted"]) == c.steps and c.steps >= per_topic * 0.9
        # garbage from a foreign node on every output topic: the node's accounting does not move
        before = dict(node.diagnostic_values())
        sent_out = fuzz_outputs(h, per_topic, seed=seed + 7)
        assert sent_out == per_topic * len(output_topics(h)) and len(output_topics(h)) >= 6
        spin_until(executor, lambda: False, 0.5)
        node.flush()
        for key in ("received", "processed", "late", "rejected", "steps", "resets", "callback_errors"):
            assert node.diagnostic_values()[key] == before[key], (key, before[key], node.diagnostic_values()[key])
        # and recovers: clean data after a backward jump equals a fresh estimator (exact)
        got, want_pred = recover(h, oracle, log.sent)
        np.testing.assert_allclose(got, want_pred, rtol=0, atol=1e-9)
        assert node.counters.time_jumps == want["time_jumps"] + 1
        assert node.counters.received == node.counters.processed + node.counters.late + \
            node.counters.rejected_total + len(node.buffer)
        return log, dict(node.diagnostic_values()), sent_out // len(output_topics(h))
    finally:
        h.close()


@pytest.mark.parametrize("node_cls,params", NODES, ids=[n.NODE_NAME for n, _ in NODES])
def test_fuzzed_messages_are_all_accounted_for(ros_context, executor, node_cls, params):
    log, _, _ = run_fuzz(ros_context, executor, node_cls, params, PER_TOPIC)
    # the stream really contained every kind of fault
    for variant in ("nan", "inf", "-inf", "huge", "zero_stamp", "empty_velocity", "extra_names",
                    "long_velocity", "late", "duplicate", "future", "malformed"):
        assert log.variants.get(variant, 0) > 0, (variant, log.variants)


def test_joint_state_with_mismatched_name_and_velocity_lengths_is_rejected(ros_context, executor):
    from conftest import stamp_of
    from sensor_msgs.msg import JointState

    h = Harness(ros_context, executor, KalmanNode)
    try:
        for k, (names, vel) in enumerate([(["motor", "elbow"], [0.1]), (["motor"], [0.1, 0.2, 0.3])]):
            msg = JointState()
            msg.header.stamp = stamp_of(100_000_000_000 + k * 5_000_000)
            msg.name, msg.velocity = names, vel
            h.pub_y.publish(msg)
        assert spin_until(executor, lambda: h.node.counters.received == 2, 10.0)
        assert h.node.counters.rejected == {"non_finite": 0, "missing_field": 0, "bad_stamp": 0, "bad_length": 2,
                                          "malformed": 0}
        assert h.node.counters.processed == 0
    finally:
        h.close()


def test_diverged_filter_is_reset_counted_and_reported(ros_context, executor):
    from conftest import simulate_linsys2

    u, y, _ = simulate_linsys2(400, seed=41)
    u = u.copy()
    u[100:105] = 1e300
    h = Harness(ros_context, executor, KalmanNode)
    try:
        with np.errstate(all="ignore"):
            h.send(u, y)
            h.wait_predicted(400)
        h.node.publish_diagnostics()
        assert spin_until(executor, lambda: h.diagnostics.get("steps") == "400", 10.0)
        assert int(h.diagnostics["resets"]) >= 1 and int(h.diagnostics["divergence_resets"]) >= 1
        assert np.mean(h.out["nis"][-100:]) < 3.0
    finally:
        h.close()
