"""Fuzzed message streams into an estimator node, with the exact accounting they must produce (not a test module).

Shared by ``test/test_fuzz_messages.py`` (~1,000 messages per topic) and ``bench/fuzz_nodes.py``
(10,000). The stream is the robot-arm default model's known-truth data on a 5 ms grid: on every
step one torque (WrenchStamped) and one joint-state (JointState velocity[0]) message, each
replaced with probability ``p_bad`` by a faulty variant, plus occasional extra messages with
faulty stamps. What the node must do with each (:data:`EXPECT`):

    variant            topic    node verdict
    nan / inf / -inf   both     rejected_non_finite
    empty_velocity     joints   rejected_missing_field   (JointState with no velocity)
    zero_stamp         both     rejected_bad_stamp
    huge (1e300)       both     processed (finite: the estimator's guards deal with it)
    extra_names        joints   rejected_bad_length (name has 2 entries, velocity 1)
    long_velocity      joints   rejected_bad_length (velocity has 3 entries, name 1)
    late (extra)       joints   late (stamp 0.3 s back: < time_jump_threshold, already processed)
    duplicate (extra)  joints   processed and superseded (same stamp twice)
    future (extra)     joints   processed; 2 time jumps (forward to it, backward after it)

``fuzz_outputs`` then publishes garbage from a second, foreign node on every topic the node
publishes (its predicted / innovation / innovation_std / forecast channels, ~/state, ~/nis and
/diagnostics, with the same message types: NaN, Inf, huge, empty and wrong-length arrays, zero
and far-future stamps): the node does not consume its own outputs, so its accounting must not
move and it must go on publishing its own predictions.

After the stream, ``recover`` sends clean data 50 s back (a backward jump: reset) and the
node's predictions must equal a fresh copy of its estimator run by the offline core.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from conftest import Harness, simulate_linsys2, spin_until

from kf_estimator.estimators.multirate import run

TS_NS = 5_000_000
T0_NS = 100_000_000_000
RECOVER_T0_NS = 50_000_000_000

REPLACE_U = ("nan", "inf", "-inf", "huge", "zero_stamp")
REPLACE_Y = ("nan", "inf", "-inf", "huge", "zero_stamp", "empty_velocity", "extra_names", "long_velocity")
EXTRA_Y = ("late", "duplicate", "future")
EXPECT = {"nan": "non_finite", "inf": "non_finite", "-inf": "non_finite", "empty_velocity": "missing_field",
          "zero_stamp": "bad_stamp", "huge": "processed", "extra_names": "bad_length", "long_velocity": "bad_length",
          "late": "late", "duplicate": "processed", "future": "processed"}
REASONS = ("non_finite", "missing_field", "bad_stamp", "bad_length")
VALUE = {"nan": float("nan"), "inf": float("inf"), "-inf": float("-inf"), "huge": 1e300}


@dataclass
class FuzzLog:
    """What was sent: per topic message counts and per variant counts."""

    sent_u: int = 0
    sent_y: int = 0
    variants: dict[str, int] = field(default_factory=dict)

    @property
    def sent(self) -> int:
        return self.sent_u + self.sent_y

    def add(self, variant: str) -> None:
        self.variants[variant] = self.variants.get(variant, 0) + 1

    def expected(self) -> dict[str, int]:
        """Expected counters: rejected by reason, late, superseded, time_jumps (stream only)."""
        out = {r: 0 for r in REASONS} | {"late": 0, "processed": 0}
        for v, n in self.variants.items():
            out[EXPECT[v]] += n
        out["processed"] = self.sent - sum(out[r] for r in REASONS) - out["late"]
        out["superseded"] = self.variants.get("duplicate", 0)
        out["time_jumps"] = 2 * self.variants.get("future", 0)
        return out


def _joints(h: Harness, t_ns: int, value: float, variant: str | None) -> None:
    from conftest import stamp_of
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.stamp = stamp_of(t_ns if variant != "zero_stamp" else 0)
    msg.name = ["motor"]
    msg.velocity = [float(VALUE.get(variant, value))]
    if variant == "empty_velocity":
        msg.velocity = []
    elif variant == "extra_names":
        msg.name = ["motor", "elbow"]
    elif variant == "long_velocity":
        msg.velocity = [float(value), 1.0, 2.0]
    h.pub_y.publish(msg)


def _torque(h: Harness, t_ns: int, value: float, variant: str | None) -> None:
    from conftest import stamp_of
    from geometry_msgs.msg import WrenchStamped

    msg = WrenchStamped()
    msg.header.stamp = stamp_of(t_ns if variant != "zero_stamp" else 0)
    msg.wrench.torque.z = float(VALUE.get(variant, value))
    h.pub_u.publish(msg)


def fuzz(h: Harness, per_topic: int, seed: int = 0, p_bad: float = 0.3, p_extra: float = 0.03) -> FuzzLog:
    """Publish about ``per_topic`` messages on each input topic (module docstring); returns the log."""
    rng = np.random.default_rng(seed)
    steps = int(per_topic / (1 + p_extra))
    u, y, _ = simulate_linsys2(steps, seed=seed + 1)
    log = FuzzLog()
    since_restart = 0
    for k in range(steps):
        t = T0_NS + k * TS_NS
        since_restart += 1
        vu = REPLACE_U[rng.integers(len(REPLACE_U))] if rng.random() < p_bad else None
        vy = REPLACE_Y[rng.integers(len(REPLACE_Y))] if rng.random() < p_bad else None
        _torque(h, t, u[k, 0], vu)
        _joints(h, t, y[k, 0], vy)
        log.sent_u += 1
        log.sent_y += 1
        for v in (vu, vy):
            if v is not None:
                log.add(v)
        if rng.random() < p_extra and log.sent_y < per_topic:
            extra = EXTRA_Y[rng.integers(len(EXTRA_Y))]
            if extra == "duplicate" and vy is None:
                _joints(h, t, y[k, 0], None)
            elif extra in ("late", "future") and since_restart > 100:
                _joints(h, t - 60 * TS_NS if extra == "late" else t + 1_000_000_000_000_000, y[k, 0], None)
                if extra == "future":
                    since_restart = 0
            else:
                extra = None
            if extra is not None:
                log.sent_y += 1
                log.add(extra)
        # lockstep: the node takes this step's messages before the next step is published, so the
        # cross-topic arrival order never exceeds the reorder window (the verdicts above stay exact)
        assert spin_until(h.executor, lambda: h.node.counters.received >= log.sent, 10.0), h.node.summary()
    return log


def output_topics(h: Harness) -> list[tuple[str, type]]:
    """(topic, message class) of every output topic of the node under test: its ``~/...`` topics and
    /diagnostics (not rclpy's own /parameter_events and /rosout)."""
    own = f"/{h.node.get_name()}/"
    return sorted({(pub.topic_name, pub.msg_type) for pub in h.node.publishers
                   if pub.topic_name.startswith(own) or pub.topic_name == "/diagnostics"}, key=lambda tc: tc[0])


def _garbage(cls: type, k: int, value: float) -> object:
    """Message ``k`` of a garbage stream of type ``cls`` (JointState, Float64, Float64MultiArray, DiagnosticArray)."""
    from conftest import stamp_of
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray

    stamp = stamp_of((0, T0_NS + k * TS_NS, 10**18)[k % 3])
    msg = cls()
    if cls is JointState:
        msg.header.stamp = stamp
        msg.name = (["motor"], [], ["motor", "elbow"])[k % 3]
        msg.velocity = ([value], [], [value, value, value], [])[k % 4]
    elif cls is Float64:
        msg.data = value
    elif cls is Float64MultiArray:
        msg.data = [value] * (k % 9)
    elif cls is DiagnosticArray:
        msg.header.stamp = stamp
        msg.status = [DiagnosticStatus(level=DiagnosticStatus.ERROR, name="fuzz_intruder",
                                       message=str(value), values=[KeyValue(key="received", value="-1")])]
    else:
        raise TypeError(f"no garbage generator for {cls.__name__}")
    return msg


def fuzz_outputs(h: Harness, per_topic: int, seed: int = 0, spin_every: int = 50) -> int:
    """Publish ``per_topic`` garbage messages on each output topic of the node from a foreign
    node (module docstring); returns the number sent. The foreign node is destroyed afterwards."""
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    rng = np.random.default_rng(seed)
    values = np.array([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, 5e-324])
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    intruder = rclpy.create_node(f"intruder_{h.node.get_name()}", context=h.ctx)
    sent = 0
    try:
        pubs = [(intruder.create_publisher(cls, topic, qos), cls) for topic, cls in output_topics(h)]
        for k in range(per_topic):
            for pub, cls in pubs:
                pub.publish(_garbage(cls, k, float(values[rng.integers(values.size)])))
                sent += 1
                if sent % spin_every == 0:
                    h.executor.spin_once(timeout_sec=0.0)
    finally:
        intruder.destroy_node()
    return sent


def recover(h: Harness, oracle: object, sent: int, steps: int = 120, seed: int = 99) -> tuple[np.ndarray, np.ndarray]:
    """Clean data from 50 s (a backward jump) after ``sent`` messages: (node predictions, core
    predictions of ``oracle``, a copy of the node's estimator taken before its first step)."""
    u, y, _ = simulate_linsys2(steps, seed=seed)
    before = len(h.out["predicted"])
    h.send(u, y, t0=RECOVER_T0_NS / 1e9)
    assert spin_until(h.executor, lambda: h.node.counters.received >= sent + 2 * steps, 30.0)
    h.node.flush()
    assert spin_until(h.executor, lambda: sum(1 for t, _ in h.out["predicted"][before:]
                                              if RECOVER_T0_NS <= t < RECOVER_T0_NS + steps * TS_NS) >= steps, 30.0), \
        f"recovery predictions missing; {h.node.summary()}"
    got = np.array([v for t, v in h.out["predicted"][before:] if RECOVER_T0_NS <= t < RECOVER_T0_NS + steps * TS_NS])
    return got, run(copy.deepcopy(oracle), u, y).y_pred[:, 0]
