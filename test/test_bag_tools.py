"""bag_player / bag_recorder as processes, determinism across replay rates, and the three-process
chain player -> kalman_node -> recorder checked against the offline core.

Every wait is bounded; the bags are short (rate 1 takes about a second).
"""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    JOINTS,
    LINSYS2,
    REPO,
    TORQUE,
    Harness,
    Proc,
    short_arm_bag,
    simulate_linsys2,
    spin_for,
    spin_until,
    write_arm_bag,
)

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.estimators.multirate import run
from kf_estimator.identification.metrics import fit_percent
from kf_estimator.model.model_file import load_model
from kf_estimator.nodes.common_params import DEFAULT_MODEL
from kf_estimator.nodes.kalman_node import KalmanNode

PY = sys.executable
VALIDATION = REPO / "bags/robot_arm_validation"
PREDICTED = "/kalman_node/predicted/joint_states_velocity_0"
INNOVATION = "/kalman_node/innovation/joint_states_velocity_0"


def player(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "kf_estimator.tools.bag_player", *args], capture_output=True, text=True,
                          timeout=timeout)


def sent_counts(stdout: str) -> dict[str, int]:
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"bag_player:\s+(/\S+): (\d+)", stdout)}


def read_raw(bag: Path) -> dict[str, list[bytes]]:
    from rosbags.rosbag2 import Reader

    out: dict[str, list[bytes]] = {}
    with Reader(bag) as r:
        for conn, _t, raw in r.messages():
            out.setdefault(conn.topic, []).append(bytes(raw))
    return out


def read_msgs(bag: Path) -> dict[str, list]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([bag]) as r:
        for conn, _t, raw in r.messages():
            out.setdefault(conn.topic, []).append(r.deserialize(raw, conn.msgtype))
    return out


@pytest.fixture(scope="module")
def short_bag(tmp_path_factory) -> tuple[Path, np.ndarray, np.ndarray]:
    return short_arm_bag(tmp_path_factory.mktemp("bags"), seed=11)


def test_player_and_recorder_round_trip_raw_bytes(tmp_path, short_bag):
    """Everything the player sends (rate 0, lossless) is recorded byte for byte: an sqlite3 bag
    recorded to mcap and an mcap bag (remapped under /m) recorded to sqlite3, concurrently."""
    bag, _, _ = short_bag
    mcap_src = tmp_path / "src_mcap"
    u, y, _ = simulate_linsys2(50, seed=12)
    write_arm_bag(mcap_src, u, y, 0.005, storage="mcap")
    out_a, out_b = tmp_path / "rec_mcap", tmp_path / "rec_sqlite3"
    rec_a = Proc("kf_estimator.tools.bag_recorder", str(out_a), "--topics", TORQUE, JOINTS, "--storage", "mcap")
    rec_b = Proc("kf_estimator.tools.bag_recorder", str(out_b), "--topics", "/m" + TORQUE, "/m" + JOINTS)
    try:
        # the recorders subscribe when the topics appear; the players wait for one subscriber each
        play_a = Proc("kf_estimator.tools.bag_player", str(bag), "--rate", "0", "-w", "1")
        play_b = Proc("kf_estimator.tools.bag_player", str(mcap_src), "--rate", "0", "-w", "1",
                      "--remap", f"{TORQUE}:=/m{TORQUE}", f"{JOINTS}:=/m{JOINTS}")
        assert play_a.p.wait(60) == 0 and play_b.p.wait(60) == 0, play_a.text() + play_b.text()
    finally:
        assert rec_a.stop() == 0 and rec_b.stop() == 0, rec_a.text() + rec_b.text()
    for src, out, play, prefix in ((bag, out_a, play_a, ""), (mcap_src, out_b, play_b, "/m")):
        want = {prefix + t: v for t, v in read_raw(src).items()}
        got = read_raw(out)
        assert sent_counts(play.text()) == {t: len(v) for t, v in want.items()}
        assert got == want, f"{ {t: len(v) for t, v in got.items()} } != { {t: len(v) for t, v in want.items()} }"


def test_player_options_offset_topics_remap_clock(tmp_path, short_bag):
    bag, _, _ = short_bag
    out = tmp_path / "rec"
    rec = Proc("kf_estimator.tools.bag_recorder", str(out), "--all")
    try:
        proc = player(str(bag), "--rate", "1", "--start-offset", "0.5", "--topics", JOINTS,
                      "--remap", f"{JOINTS}:=/replay/joints", "--clock", "100", "--wait-for-subscribers", "1",
                      "--delay", "0.3")
        assert proc.returncode == 0, proc.stderr
    finally:
        assert rec.stop() == 0
    msgs = read_msgs(out)
    # log times of joints are t0 + (2k + 1) Ts/2 -> the last 100 of 200 are at or after t0 + 0.5 s
    assert sent_counts(proc.stdout) == {"/replay/joints": 100}
    assert len(msgs["/replay/joints"]) == 100 and TORQUE not in msgs and JOINTS not in msgs
    clock = [m.clock.sec + m.clock.nanosec * 1e-9 for m in msgs["/clock"]]
    assert len(clock) >= 5 and np.all(np.diff(clock) >= 0)
    assert 100.5 - 1e-6 <= clock[0] and clock[-1] <= 101.0


def test_clock_while_sleeping_keeps_the_bag_time_to_the_nanosecond(monkeypatch):
    """/clock at rate > 0 is the bag time where playing started plus the scaled wall time since, in
    integer ns: an epoch-ns stamp (about 1.7e18) taken through a float lands on a 256 ns grid."""
    from types import SimpleNamespace

    from kf_estimator.tools import bag_player

    sent = []
    node = SimpleNamespace(create_publisher=lambda *_a: SimpleNamespace(publish=sent.append))
    clock = bag_player.ClockPublisher(node, 100.0, 2.0)
    clock.bag0, clock.wall0 = 1_700_000_000_123_456_789, 50.0
    monkeypatch.setattr(bag_player.time, "monotonic", lambda: 50.25)
    clock.tick()
    assert [(m.clock.sec, m.clock.nanosec) for m in sent] == [(1_700_000_000, 623_456_789)]


def test_looping_player_stops_on_sigterm_and_recorder_on_duration(tmp_path, short_bag):
    bag, _, _ = short_bag
    out = tmp_path / "rec"
    p = Proc("kf_estimator.tools.bag_player", str(bag), "--rate", "20", "--loop", "-w", "1", "--topics", JOINTS)
    # 4 s from the recorder's start: room for the player's start-up and discovery on a loaded machine
    rec = Proc("kf_estimator.tools.bag_recorder", str(out), "--topics", JOINTS, "--duration", "4")
    try:
        assert rec.p.wait(60) == 0, rec.text()          # ends by itself after --duration
    finally:
        assert p.stop(sig=signal.SIGTERM) == 0, p.text()
    total = int(re.search(r"sent (\d+) messages", p.text()).group(1))
    assert total > 200                                  # more than one pass of the 200 joint messages
    wrote = int(re.search(r"wrote (\d+) messages", rec.text()).group(1))
    assert wrote > 200 and len(read_raw(out)[JOINTS]) == wrote   # closed cleanly: all of it readable



def _readable(bag: Path) -> dict[str, list[bytes]] | None:
    """The bag's messages, or None while it cannot be opened (no metadata.yaml yet, a write under way)."""
    try:
        return read_raw(bag)
    except Exception:   # noqa: BLE001 - any reader failure means "not readable now"
        return None


def test_recorder_killed_with_sigkill_leaves_a_readable_sqlite3_bag(tmp_path, short_bag):
    """A recorder that received every message and is then killed (SIGKILL: no handler, no close) leaves a
    bag rosbags opens, holding every message committed before the kill; ``--reindex`` rebuilds its
    metadata.yaml from the database alone, with the same counts as rosbags' own metadata of the source."""
    bag, _, _ = short_bag
    want = read_raw(bag)
    out = tmp_path / "killed"
    rec = Proc("kf_estimator.tools.bag_recorder", str(out), "--topics", TORQUE, JOINTS, "--checkpoint", "0.2")
    try:
        play = player(str(bag), "--rate", "0", "-w", "1")
        assert play.returncode == 0, play.stderr
        assert sent_counts(play.stdout) == {t: len(v) for t, v in want.items()}
        # every message committed: the bag is readable while the recorder runs (bounded wait)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and _readable(out) != want:
            time.sleep(0.2)
    finally:
        rec.p.kill()
        rec.p.wait(10)
    assert rec.p.returncode == -signal.SIGKILL
    assert read_raw(out) == want, {t: len(v) for t, v in (_readable(out) or {}).items()}
    (out / "metadata.yaml").unlink()
    proc = subprocess.run([PY, "-m", "kf_estimator.tools.bag_recorder", "--reindex", str(out)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert f"{sum(map(len, want.values()))} messages on 2 topics" in proc.stdout
    assert read_raw(out) == want


def test_same_predictions_at_rate_1_10_and_0_and_every_message_accounted(ros_context, executor, short_bag):
    """One bag replayed at rates 1, 10 and 0 (concurrently, each remapped under its own prefix into its
    own kalman_node): identical outputs, equal to the core, and every sent message accounted for."""
    bag, u, y = short_bag
    tr = run(build_estimator("kalman", load_model(LINSYS2)), u, y)   # the Harness's model
    rates = {"1": "/r1", "10": "/r10", "0": "/r0"}
    harness = {r: Harness(ros_context, executor, KalmanNode, node_name=f"kalman{p[1:]}", prefix=p, flush_timeout=1.0)
               for r, p in rates.items()}
    plays = {r: subprocess.Popen([PY, "-m", "kf_estimator.tools.bag_player", str(bag), "--rate", r, "-w", "1",
                                  "--remap", f"{TORQUE}:={p}{TORQUE}", f"{JOINTS}:={p}{JOINTS}"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for r, p in rates.items()}
    try:
        assert spin_until(executor, lambda: all(p.poll() is not None for p in plays.values()), 60.0)
        sent = {}
        for r, p in plays.items():
            stdout, stderr = p.communicate(timeout=5)
            assert p.returncode == 0, stderr
            sent[r] = sum(sent_counts(stdout).values())
        assert set(sent.values()) == {400}

        def done() -> bool:
            return all(h.node.counters.processed + h.node.counters.late + h.node.counters.rejected_total == 400
                       and len(h.out["predicted"]) == 200 for h in harness.values())

        assert spin_until(executor, done, 20.0), [h.node.summary() for h in harness.values()]
        spin_for(executor, 0.1)
        for h in harness.values():
            c = h.node.counters
            assert c.received == 400 and c.processed == 400 and c.late == 0 and c.rejected_total == 0
        ref = harness["0"]
        assert len(ref.out["predicted"]) == 200 and len(ref.out["innovation"]) == 200
        np.testing.assert_allclose(ref.values("predicted"), tr.y_pred[:, 0], rtol=0, atol=1e-12)
        for r in ("1", "10"):
            h = harness[r]
            assert [t for t, _ in h.out["predicted"]] == [t for t, _ in ref.out["predicted"]]
            assert [t for t, _ in h.out["innovation"]] == [t for t, _ in ref.out["innovation"]]
            np.testing.assert_allclose(h.values("predicted"), ref.values("predicted"), rtol=0, atol=1e-12)
            np.testing.assert_allclose(h.values("innovation"), ref.values("innovation"), rtol=0, atol=1e-12)
    finally:
        for p in plays.values():
            if p.poll() is None:
                p.kill()
        for h in harness.values():
            h.close()


def test_one_replay_into_each_of_the_four_nodes_matches_the_core(ros_context, executor, short_bag):
    """bag_player (rate 0, waiting for 4 subscribers) feeds kalman_node, ekf_node, ukf_node and pf_node
    at once; each publishes the predictions and innovations of its offline core estimator."""
    from kf_estimator.nodes.ekf_node import EKFNode
    from kf_estimator.nodes.pf_node import PFNode
    from kf_estimator.nodes.ukf_node import UKFNode

    bag, u, y = short_bag
    model = load_model(LINSYS2)                      # the Harness's model (the data come from it)
    cases = {"kalman": (KalmanNode, {}), "ekf": (EKFNode, {}), "ukf": (UKFNode, {"alpha": 0.5, "kappa": 1.0}),
             "pf": (PFNode, {"particles": 300, "seed": 3})}
    harness = {k: Harness(ros_context, executor, cls, flush_timeout=1.0, **opts) for k, (cls, opts) in cases.items()}
    try:
        p = subprocess.Popen([PY, "-m", "kf_estimator.tools.bag_player", str(bag), "--rate", "0", "-w", "4"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert spin_until(executor, lambda: p.poll() is not None, 60.0)
        stdout, stderr = p.communicate(timeout=5)
        assert p.returncode == 0, stderr
        assert spin_until(executor, lambda: all(len(h.out["predicted"]) == 200 for h in harness.values()), 30.0)
        spin_for(executor, 0.1)
        for kind, h in harness.items():
            tr = run(build_estimator(kind, model, **cases[kind][1]), u, y)
            np.testing.assert_allclose(h.values("predicted"), tr.y_pred[:, 0], rtol=0, atol=1e-12, err_msg=kind)
            np.testing.assert_allclose(h.values("innovation"), tr.innovation[:, 0], rtol=0, atol=1e-12, err_msg=kind)
            fit_node, fit_core = fit_percent(y, h.values("predicted"))[0], fit_percent(y, tr.y_pred)[0]
            assert abs(fit_node - fit_core) < 1e-9, kind
            c = h.node.counters
            assert (c.received, c.processed, c.late, c.rejected_total) == (400, 400, 0, 0), kind
    finally:
        for h in harness.values():
            h.close()


def _watch_diagnostics(ctx, executor, node_name: str):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    seen: dict[str, str] = {}
    watcher = rclpy.create_node("diag_watcher", context=ctx)

    def on_diag(msg):
        for st in msg.status:
            if st.name.startswith(f"/{node_name}"):
                seen.clear()
                seen.update({kv.key: kv.value for kv in st.values})

    watcher.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    executor.add_node(watcher)
    return seen


@pytest.mark.skipif(not VALIDATION.exists(), reason="demo bag bags/robot_arm_validation not generated")
def test_three_processes_validation_fit_equals_the_core(tmp_path, ros_context, executor):
    """bag_player, kalman_node and bag_recorder as separate processes on the validation demo bag.

    The recorded ~/predicted and ~/innovation equal the offline core on the bag's samples (the
    1-step fit; correction_every 10 is checked in-process in test_nodes.py); the node accounts
    for every message the player sent.
    """
    every = 1
    from kf_estimator.data.bag_reader import read_bag

    data = read_bag(VALIDATION, [f"{TORQUE}:wrench.torque.z"], [f"{JOINTS}:velocity[0]"])
    tr = run(build_estimator("kalman", load_model(REPO / DEFAULT_MODEL)), data.u, data.y,
             correction_every=every)
    params = tmp_path / "kalman.yaml"
    params.write_text("/**:\n  ros__parameters:\n    qos: reliable\n    qos_depth: 0\n    flush_timeout: 1.0\n"
                      f"    diagnostics_period: 0.25\n    correction_every: {every}\n")
    out = tmp_path / "recorded"
    seen = _watch_diagnostics(ros_context, executor, "kalman_node")
    rec = Proc("kf_estimator.tools.bag_recorder", str(out), "--topics", PREDICTED, INNOVATION)
    node = Proc("kf_estimator.nodes.kalman_node", "--ros-args", "--params-file", str(params))
    try:
        assert rec.wait_line(f"recording {PREDICTED}", 30) and rec.wait_line(f"recording {INNOVATION}", 10), \
            rec.text() + node.text()
        play = player(str(VALIDATION), "--rate", "0", "--wait-for-subscribers", "1")
        assert play.returncode == 0, play.stderr
        sent = sum(sent_counts(play.stdout).values())
        assert sent == 4000
        assert spin_until(executor, lambda: seen.get("processed") == str(sent), 60.0), (seen, node.text())
        spin_for(executor, 0.5)
    finally:
        node_rc = node.stop()
        rec_rc = rec.stop()
    assert node_rc == 0 and rec_rc == 0, node.text() + rec.text()
    summary = re.search(r"kalman_node: received=(\d+) processed=(\d+) late=(\d+) rejected=(\d+)", node.text())
    assert summary and [int(g) for g in summary.groups()] == [sent, sent, 0, 0], node.text()
    msgs = read_msgs(out)
    pred = sorted((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.velocity[0]) for m in msgs[PREDICTED])
    innov = sorted((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.velocity[0]) for m in msgs[INNOVATION])
    assert len(pred) == data.N == 2000
    assert pred[0][0] == int(round(data.t0 * 1e9)) and pred[1][0] - pred[0][0] == 5_000_000
    y_pred = np.array([v for _, v in pred])
    np.testing.assert_allclose(y_pred, tr.y_pred[:, 0], rtol=0, atol=1e-12)
    assert len(innov) == int(tr.corrected.sum())
    np.testing.assert_allclose([v for _, v in innov], tr.innovation[tr.corrected, 0], rtol=0, atol=1e-12)
    fit_node, fit_core = fit_percent(data.y, y_pred)[0], fit_percent(data.y, tr.y_pred)[0]
    assert abs(fit_node - fit_core) < 1e-9
    print(f"correction_every={every}: node fit {fit_node:.6f} %, core fit {fit_core:.6f} %")


def test_node_exit_waits_for_reliable_subscribers_at_most_its_bound(tmp_path, short_bag):
    """At exit a node waits until its reliable subscribers acknowledged its outputs, at most
    EXIT_DELIVERY_S: a recorder frozen with SIGSTOP (it cannot acknowledge) holds the node's exit
    for that bound, with a warning (what it did not acknowledge is lost with the node's writers)."""
    from kf_estimator.nodes.runner import EXIT_DELIVERY_S

    bag, _, _ = short_bag
    params = tmp_path / "kalman.yaml"
    params.write_text("/**:\n  ros__parameters:\n    qos: reliable\n    qos_depth: 0\n")
    rec = Proc("kf_estimator.tools.bag_recorder", str(tmp_path / "recorded"), "--topics", PREDICTED)
    node = Proc("kf_estimator.nodes.kalman_node", "--ros-args", "--params-file", str(params))
    try:
        assert rec.wait_line(f"recording {PREDICTED}", 30), rec.text() + node.text()
        rec.p.send_signal(signal.SIGSTOP)
        play = player(str(bag), "--rate", "0", "--wait-for-subscribers", "1")
        assert play.returncode == 0, play.stderr
        t0 = time.monotonic()
        node_rc = node.stop()
        held = time.monotonic() - t0
        rec.p.send_signal(signal.SIGCONT)
    finally:
        if rec.p.poll() is None:
            rec.p.send_signal(signal.SIGCONT)
        node.stop()
        rec_rc = rec.stop()
    assert node_rc == 0 and rec_rc == 0, node.text() + rec.text()
    assert "did not acknowledge every output" in node.text(), node.text()
    assert EXIT_DELIVERY_S - 0.2 <= held < EXIT_DELIVERY_S + 8.0, held


def test_default_parameters_give_the_same_numbers_at_rate_0_and_1(ros_context, executor, tmp_path):
    """Cross-topic arrival skew does not matter (per-topic watermark): one 1000-step bag (2000 messages)
    replayed at rate 0 and rate 1 into kalman_nodes with the default time parameters (reorder_window,
    flush_timeout, time_jump_threshold, model; only the topics remapped and correction_every 1 / 10):
    every message processed, none late, and the predictions and innovations equal the offline core's
    (so equal across rates) to 1e-12. The subscriptions are reliable keep-all (qos: reliable,
    qos_depth: 0): with the default best-effort sensor_data QoS a node that falls behind a rate-0
    replay loses messages in DDS (measured: 230 of 2000 received), which no scheduling can recover."""
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    N = 1000
    u, y, _ = simulate_linsys2(N, seed=13)
    bag = tmp_path / "skew"
    write_arm_bag(bag, u, y, 0.005)
    model = load_model(REPO / DEFAULT_MODEL)        # the nodes run their default model
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    tester = rclpy.create_node("skew_tester", context=ros_context)
    executor.add_node(tester)
    nodes, out = {}, {}
    for rate in ("0", "1"):
        for every in (1, 10):
            name, prefix = f"skew_r{rate}_e{every}", f"/d{rate}"
            nodes[rate, every] = KalmanNode(context=ros_context, node_name=name, parameter_overrides=[
                Parameter("inputs", value=[f"{prefix}{TORQUE}:wrench.torque.z"]),
                Parameter("outputs", value=[f"{prefix}{JOINTS}:velocity[0]"]),
                Parameter("correction_every", value=every), Parameter("qos", value="reliable"),
                Parameter("qos_depth", value=0)])
            executor.add_node(nodes[rate, every])
            out[rate, every] = {"predicted": [], "innovation": []}
            for key in ("predicted", "innovation"):
                tester.create_subscription(JointState, f"/{name}/{key}/joint_states_velocity_0",
                                           lambda m, o=out[rate, every][key]: o.append(m.velocity[0]), qos)
    plays = {r: subprocess.Popen([PY, "-m", "kf_estimator.tools.bag_player", str(bag), "--rate", r, "-w", "2",
                                  "--remap", f"{TORQUE}:=/d{r}{TORQUE}", f"{JOINTS}:=/d{r}{JOINTS}"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for r in ("0", "1")}
    try:
        assert spin_until(executor, lambda: all(p.poll() is not None for p in plays.values()), 60.0)
        for p in plays.values():
            stdout, stderr = p.communicate(timeout=5)
            assert p.returncode == 0 and sum(sent_counts(stdout).values()) == 2 * N, stderr
        assert spin_until(executor, lambda: all(len(o["predicted"]) == N for o in out.values()), 30.0), \
            [n.summary() for n in nodes.values()]
        spin_for(executor, 0.2)
        for (rate, every), node in nodes.items():
            c = node.counters
            assert (c.received, c.processed, c.late, c.rejected_total) == (2 * N, 2 * N, 0, 0), (rate, every,
                                                                                                 node.summary())
            tr = run(build_estimator("kalman", model), u, y, correction_every=every)
            np.testing.assert_allclose(out[rate, every]["predicted"], tr.y_pred[:, 0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(out[rate, every]["innovation"], tr.innovation[tr.corrected, 0],
                                       rtol=0, atol=1e-12)
    finally:
        for p in plays.values():
            if p.poll() is None:
                p.kill()
        for n in list(nodes.values()) + [tester]:
            executor.remove_node(n)
            n.destroy_node()
