"""Items 2, 3 and 5: node throughput and latency, replay speed with identical outputs, memory.

Every run is two processes on an isolated ROS domain (localhost discovery): the node under
test in ``node_host.py`` (its own process, spun like its console script, reliable keep-all
subscriptions) and ``bag_player --rate R --wait-for-subscribers 1`` publishing the recorded
CDR bytes. A bag_player that fails at rate 0 ("cannot publish data": Fast DDS gives up on a
full keep-all writer history) is recorded as a failed run, not retried.

2. Throughput: a 60 s robot-arm bag (24,000 messages) at ``--rate 0`` (as fast as the node
   acknowledges: saturation) through the bare echo node, kalman_node and pf_node, and a 240 s
   mobile-robot bag (Twist + Odometry, 24,000 messages) through the echo node and kalman_node,
   ``repeats`` interleaved runs; messages/s = messages received / (last callback end - first callback
   start) in the node process, and per CPU second of the node process (independent of how fast
   the player feeds it); latency = callback entry -> return of the step's last publish.
3. Replay: the robot-arm and UAV validation bags at ``--rate 0`` through the sink (a raw
   subscriber doing nothing: the player's bound), the echo node and the estimator nodes, and
   in the estimator node's own process (``replay``'s feed loop), ``REPLAY_REPEATS`` interleaved
   full runs each: data seconds per wall second (bag duration / the node's processing span) of
   the fastest run with the spread of all, late messages (dropped by the reorder buffer) and time
   jumps (the most of any run) and corrected steps; outputs of a short segment (2 s arm, 5 s
   UAV) at rate 0 compared with rate 1, step by step (stamps, predictions, innovations, S).
5. Memory: a 10-minute robot-arm bag (240,000 messages) through the echo node, kalman_node
   and pf_node, at ``--rate 0`` (saturated: the node's middleware queues hold a backlog; the
   goal) and at a rate each keeps up with (``MEMORY_PACED_RATE``): peak RSS and the RSS growth
   from the end of warm-up (10 % of the messages) to the end.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import BAGS, OUT, REPO, fmt, table
from synth import long_arm_bag, robot_bag, segment_bag

PY = sys.executable
HOST = str(Path(__file__).with_name("node_host.py"))
ARM_TOPICS = ["/robot_arm/motor_torque:geometry_msgs/msg/WrenchStamped",
              "/robot_arm/joint_states:sensor_msgs/msg/JointState"]
COMMON_PARAMS = {"qos": "reliable", "qos_depth": 0}
UAV_PARAMS = {
    "model_file": str(REPO / "config/models/seed001_uav_lateral.yaml"),
    "inputs": ["/uav/setpoint:point.y"],
    "outputs": ["/uav/position:point.y", "/uav/imu:linear_acceleration.y@world"],
}
ESTIMATOR_NODES = ("kalman", "ekf", "ukf", "pf")
#: nodes of the memory runs: the bare echo node (its RSS is rclpy's and Fast DDS's alone) and ours
MEMORY_NODES = ("echo", "kalman", "pf")
#: the paced memory runs: a bag_player rate each node keeps up with (about half its messages/s at
#: saturation, item 2), so that no backlog builds in its middleware queues
MEMORY_PACED_RATE = {"echo": 10.0, "kalman": 10.0, "pf": 5.0}
#: nodes replayed per bag (the UAV EKF/UKF runs add minutes and nothing the arm runs do not show)
REPLAY_NODES = {"robot_arm_validation": ESTIMATOR_NODES, "uav_prbs3": ("kalman", "pf")}
#: executor of the replay runs (node_host --executor; auto = what the console scripts pick)
REPLAY_EXECUTOR = os.environ.get("BENCH_REPLAY_EXECUTOR", "auto")
#: interleaved full replays per node and bag (each way); a row reports the fastest (single runs of
#: 0.3-1 s spread up to 2x between runs on this shared host)
REPLAY_REPEATS = int(os.environ.get("BENCH_REPLAY_REPEATS", "3"))
_domain = [0]

#: bag_player failures seen in this run (case, error)
PLAYER_FAILURES: list[dict] = []
PLAYER = [PY, "-m", "kf_estimator.tools.bag_player"]


def bag_info(path: Path) -> tuple[int, float, list[str]]:
    """(message count, duration s, ['topic:type', ...]) of a bag."""
    from rosbags.rosbag2 import Reader

    with Reader(path) as r:
        return r.message_count, r.duration / 1e9, [f"{c.topic}:{c.msgtype}" for c in r.connections]


def env() -> dict[str, str]:
    """Environment of one run: a fresh ROS domain (102-149), localhost discovery, one BLAS thread."""
    _domain[0] += 1
    e = dict(os.environ)
    e.update(ROS_DOMAIN_ID=str(102 + (os.getpid() + _domain[0]) % 48), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
             OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", RCUTILS_LOGGING_BUFFERED_STREAM="0")
    return e


def replay_in_process(node: str, bag: Path, params: dict | None = None, record: bool = False,
                      timeout: float = 900.0) -> dict:
    """``bag`` fed to ``node`` in its own process (node_host --bag: the ``replay`` command's
    feed_bag); the node host's JSON with the bag's figures."""
    count, duration, _ = bag_info(bag)
    tag = f"{node}_{bag.name}_inproc_{time.monotonic_ns()}"
    out = OUT / "runs" / f"{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [PY, HOST, "--node", node, "--expect", str(count), "--out", str(out), "--timeout", str(timeout),
           "--bag", str(bag)]
    for k, v in {**COMMON_PARAMS, **(params or {})}.items():
        cmd += ["--param", f"{k}={json.dumps(v)}"]
    if record:
        cmd.append("--record")
    proc = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=timeout + 60)
    if proc.returncode != 0 or not out.exists():
        raise RuntimeError(f"{node} in-process on {bag.name}: rc {proc.returncode} {proc.stderr[-2000:]}")
    res = json.loads(out.read_text())
    out.unlink()
    res.update(bag=bag.name, bag_messages=count, bag_seconds=duration)
    return res


def replay(node: str, bag: Path, rate: float = 0.0, params: dict | None = None, record: bool = False,
           timeout: float = 900.0, executor: str = "auto", clock: float | None = None) -> dict:
    """Play ``bag`` at ``rate`` with bag_player through ``node`` spun by ``executor`` (node_host
    --executor); the node host's JSON plus the player's wall time, or ``{"failed": error}`` when
    the player fails to publish. ``clock``: the player publishes /clock at that rate (bag_player
    --clock) and the node, echo and sink included, runs on it (use_sim_time)."""
    count, duration, topics = bag_info(bag)
    if rate > 0:
        timeout = min(timeout, 60.0 + 2.0 * duration / rate)
    tag = f"{node}_{bag.name}_r{rate:g}_{time.monotonic_ns()}"
    out, ready = OUT / "runs" / f"{tag}.json", OUT / "runs" / f"{tag}.ready"
    out.parent.mkdir(parents=True, exist_ok=True)
    e = env()
    cmd = [PY, HOST, "--node", node, "--expect", str(count), "--out", str(out), "--ready", str(ready),
           "--timeout", str(timeout), "--executor", executor]
    if node in PEER_LABELS:
        cmd += [a for t in topics for a in ("--topic", t)] + (["--sim-time"] if clock else [])
    else:
        for k, v in {**COMMON_PARAMS, **(params or {}), **({"use_sim_time": True} if clock else {})}.items():
            cmd += ["--param", f"{k}={json.dumps(v)}"]
    if record:
        cmd.append("--record")
    host = subprocess.Popen(cmd, env=e, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 60
        while not ready.exists() and host.poll() is None and time.monotonic() < t_end:
            time.sleep(0.02)
        if not ready.exists():
            raise RuntimeError(f"{node} did not start: {host.stderr.read()[-2000:] if host.poll() is not None else ''}")
        t0 = time.monotonic()
        proc = subprocess.run(PLAYER + [str(bag), "--rate", str(rate), "--wait-timeout", "60",
                                        *(["--clock", str(clock)] if clock else []),
                                        "--wait-for-subscribers", "1"],
                              env=e, capture_output=True, text=True, timeout=timeout)
        player_wall = time.monotonic() - t0
        if proc.returncode != 0 and "cannot publish data" in proc.stderr:
            failure = {"node": node, "bag": bag.name, "rate": rate, "after_s": player_wall,
                       "error": proc.stderr.strip().splitlines()[-1]}
            PLAYER_FAILURES.append(failure)
            host.kill()
            host.wait()
            ready.unlink(missing_ok=True)
            return {"failed": failure["error"], "after_s": player_wall}
        _, err = host.communicate(timeout=timeout)
    finally:
        if host.poll() is None:
            host.kill()
            host.wait()
    if proc.returncode != 0 or host.returncode != 0 or not out.exists():
        raise RuntimeError(f"{node} on {bag.name} at rate {rate}: player rc {proc.returncode} "
                           f"{proc.stdout[-500:]} {proc.stderr[-1000:]}; host rc {host.returncode} {err[-2000:]}")
    res = json.loads(out.read_text())
    out.unlink()
    ready.unlink(missing_ok=True)
    res.update(bag=bag.name, rate=rate, bag_messages=count, bag_seconds=duration, player_wall_s=player_wall)
    return res


#: executors of the throughput runs: what the console scripts pick (auto) and the one it falls back to
THROUGHPUT_EXECUTORS = ("auto", "single_threaded")


def _throughput_rows(runs: dict[str, list[dict]]) -> dict:
    """Median figures per node of interleaved runs, and the ratios to the echo node of the same executor."""
    rows = {}
    for node, rs in runs.items():
        rows[node] = {
            "executor": rs[0]["executor"],
            "msgs_per_s": statistics.median(r["msgs_per_s"] for r in rs),
            "msgs_per_s_runs": [r["msgs_per_s"] for r in rs],
            "latency_p50_us": statistics.median(r["latency_us"]["p50"] for r in rs),
            "latency_p99_us": statistics.median(r["latency_us"]["p99"] for r in rs),
            "busy_fraction": statistics.median(r["busy_fraction"] for r in rs),
            "idle_fraction": statistics.median(r["idle_fraction"] for r in rs),
            "msgs_per_cpu_s": statistics.median(r["msgs_per_cpu_s"] for r in rs),
            "received": [r["received"] for r in rs], "expected": rs[0]["expected"],
            "late": [_late(r) for r in rs],
        }
    echo = rows["echo"]
    ours = [n for n in rows if n != "echo"]
    ratios = {f"{n}_over_echo": rows[n]["msgs_per_s"] / echo["msgs_per_s"] for n in ours}
    ratios.update({f"{n}_over_echo_per_cpu_s": rows[n]["msgs_per_cpu_s"] / echo["msgs_per_cpu_s"] for n in ours})
    return {"nodes": rows, "ratios": ratios}


def _goals(ratios: dict) -> dict:
    """The kalman node's goals: at least 0.8x the echo node's messages/s, and per CPU second."""
    return {"kalman_node_at_least_0.8x_echo": {"value": ratios["kalman_over_echo"], "target": ">= 0.8",
                                               "met": ratios["kalman_over_echo"] >= 0.8},
            "kalman_node_at_least_0.8x_echo_per_cpu_second": {
                "value": ratios["kalman_over_echo_per_cpu_s"], "target": ">= 0.8",
                "met": ratios["kalman_over_echo_per_cpu_s"] >= 0.8}}


#: the throughput cases: name -> (nodes run); the bag and parameters come from :func:`_case`
THROUGHPUT_CASES = {"robot_arm": ("echo", "kalman", "pf"), "twist_odometry": ("echo", "kalman")}
#: /clock rate (Hz of bag time) of the cases whose input has no header: its messages take the
#: node clock on arrival, the player's clock (one tick per 20 ms sample) puts them in the bag's time
THROUGHPUT_CLOCK = {"twist_odometry": 50.0}


def _case(name: str) -> tuple[Path, dict]:
    """(bag, estimator parameters) of a throughput case: the 60 s robot-arm bag (WrenchStamped +
    JointState at 200 Hz, the nodes' defaults) or 240 s of the mobile robot (Twist + Odometry at 50
    Hz, no topic_types: the nodes take the types from the player's publishers; every node, the echo
    node too, runs on the player's /clock: :data:`THROUGHPUT_CLOCK`)."""
    if name == "robot_arm":
        return long_arm_bag(OUT / "bags" / "arm_60s", 60), {}
    bag, model = robot_bag(OUT / "bags" / "robot_240s", 240)
    return bag, {"model_file": str(model), "inputs": ["/cmd_vel:linear.x"], "outputs": ["/odom:twist.twist.linear.x"]}


def throughput(repeats: int, cases: tuple[str, ...] = tuple(THROUGHPUT_CASES)) -> dict:
    """Item 2, for every executor of :data:`THROUGHPUT_EXECUTORS` (echo and estimator nodes spun
    alike) and every case of ``cases``; the top-level figures and goals are the first case's on the
    first executor (what the console scripts use), each case has its own under ``cases``."""
    out: dict = {"repeats": repeats, "cases": {}}
    for case in cases:
        bag, params = _case(case)
        runs = {ex: {n: [] for n in THROUGHPUT_CASES[case]} for ex in THROUGHPUT_EXECUTORS}
        for _ in range(repeats):
            for ex, by_node in runs.items():
                for node in by_node:
                    by_node[node].append(replay(node, bag, params=params if node != "echo" else None, executor=ex,
                                                clock=THROUGHPUT_CLOCK.get(case)))
        per_executor = {ex: _throughput_rows(r) for ex, r in runs.items()}
        main = per_executor[THROUGHPUT_EXECUTORS[0]]
        out["cases"][case] = {"bag": bag.name, "messages": runs[THROUGHPUT_EXECUTORS[0]]["echo"][0]["bag_messages"],
                              "nodes": main["nodes"], "ratios": main["ratios"], "executors": per_executor,
                              "goals": _goals(main["ratios"])}
    first = out["cases"][cases[0]]
    out.update({k: first[k] for k in ("bag", "messages", "nodes", "ratios", "executors", "goals")})
    return out


def _steps(res: dict) -> np.ndarray:
    return np.array(res["steps"], dtype=float)


def _late(res: dict) -> int | None:
    """Late messages (dropped by the node's reorder buffer) of one run."""
    c = dict(kv.split("=", 1) for kv in res.get("summary", "").split())
    return int(c["late"]) if "late" in c else None


def _full(res: dict) -> dict:
    """The replay figures of one full rate-0 run (or its failure)."""
    if "failed" in res:
        return {"failed": res["failed"], "after_s": res["after_s"]}
    c = dict(kv.split("=", 1) for kv in res["summary"].split()) if res["summary"] else {}
    return {"messages": res["received"], "expected": res["expected"], "data_s": res["bag_seconds"],
            "node_span_s": res["span_s"], "player_wall_s": res["player_wall_s"],
            "x_real_time": res["bag_seconds"] / res["span_s"],
            "x_real_time_player_wall": res["bag_seconds"] / res["player_wall_s"],
            "cpu_us_per_message": 1e6 * res["cpu_s"] / max(res["received"], 1),
            "late": int(c["late"]) if "late" in c else None, "executor": res.get("executor"),
            "time_jumps": int(c["time_jumps"]) if "time_jumps" in c else None,
            "corrections": int(c["corrections"]) if "corrections" in c else None,
            "steps": int(c["steps"]) if "steps" in c else None, "summary": res["summary"]}


def _in_process(res: dict) -> dict:
    """The figures of one full in-process replay (x real time = data s / wall s of the feeding loop:
    bag reading, deserialisation and the node's callbacks)."""
    c = dict(kv.split("=", 1) for kv in res["summary"].split()) if res["summary"] else {}
    ip = res["in_process"]
    return {"messages": res["received"], "expected": res["expected"], "data_s": res["bag_seconds"],
            "wall_s": ip["wall_s"], "x_real_time": res["bag_seconds"] / ip["wall_s"],
            "late": int(c["late"]) if "late" in c else None,
            "time_jumps": int(c["time_jumps"]) if "time_jumps" in c else None,
            "corrections": int(c["corrections"]) if "corrections" in c else None,
            "steps": int(c["steps"]) if "steps" in c else None, "summary": res["summary"]}


def _fastest(runs: list[dict]) -> dict:
    """The fastest of interleaved runs' figures (by x real time) with every run's x real time
    (``x_real_time_runs``) and the largest late / time-jump counts of any of them; a failed run
    makes the whole row a failure."""
    failed = next((r for r in runs if "failed" in r), None)
    if failed is not None:
        return failed
    best = dict(max(runs, key=lambda r: r["x_real_time"]))
    best["x_real_time_runs"] = [r["x_real_time"] for r in runs]
    for k in ("late", "time_jumps"):
        counts = [r[k] for r in runs if r[k] is not None]
        best[k] = max(counts) if counts else None
    return best


def _runs(x: dict) -> str:
    """'; runs 16.4-26.3x' (the spread of a row's runs) or '' for a single run."""
    xs = x.get("x_real_time_runs") or []
    return f"; runs {fmt(min(xs))}-{fmt(max(xs))}x" if len(xs) > 1 else ""


def _same_steps(a: np.ndarray, b: np.ndarray) -> dict:
    """Step-by-step comparison of two recorded runs (stamps, predictions, innovations, S)."""
    same_shape = a.shape == b.shape
    diff = float(np.nanmax(np.abs(a - b))) if same_shape and a.size else None
    nan_same = bool(same_shape and np.array_equal(np.isnan(a), np.isnan(b)))
    return {"steps": int(a.shape[0]) if a.size else 0, "max_abs_diff": diff,
            "identical": bool(same_shape and nan_same and diff == 0.0)}


#: the replay rows of the peers: the bound of any subscriber through bag_player, the bare rclpy node
PEER_LABELS = {"sink": "sink (raw subscriber doing nothing: bag_player's bound)",
               "echo": "echo (bare rclpy node, typed messages)"}


def replay_speed() -> dict:
    """Item 3: every full replay through bag_player and in one process (``replay``)."""
    cases = [("robot_arm_validation", BAGS / "robot_arm_validation", {}, 2.0),
             ("uav_prbs3", BAGS / "uav_prbs3", UAV_PARAMS, 5.0)]
    rows = []
    for name, bag, params, seg_s in cases:
        seg = segment_bag(bag, OUT / "bags" / f"{name}_{seg_s:g}s", seg_s)
        nodes = ("sink", "echo", *REPLAY_NODES[name])
        full: dict[str, list[dict]] = {node: [] for node in nodes}
        inproc: dict[str, list[dict]] = {node: [] for node in nodes if node not in PEER_LABELS}
        for _ in range(REPLAY_REPEATS):   # interleaved: a slow spell of the host hits every node alike
            for node in nodes:
                full[node].append(_full(replay(node, bag, 0.0, params, executor=REPLAY_EXECUTOR)))
                if node in inproc:
                    inproc[node].append(_in_process(replay_in_process(node, bag, params)))
        for node in nodes:
            row = {"bag": name, "node": PEER_LABELS.get(node, node), "bag_player": _fastest(full[node]),
                   "identical_to_rate1": None}
            if node not in PEER_LABELS:
                slow = replay(node, seg, 1.0, params, record=True, executor=REPLAY_EXECUTOR)
                b = _steps(slow)
                row.update(segment_s=seg_s, segment_steps_rate1=int(b.shape[0]) if b.size else 0,
                           segment_late_rate1=_late(slow))
                fast = replay(node, seg, 0.0, params, record=True, executor=REPLAY_EXECUTOR)
                row["segment_bag_player"] = {**_same_steps(_steps(fast), b), "late": _late(fast)}
                row["in_process"] = _fastest(inproc[node])
                fast = replay_in_process(node, seg, params, record=True)
                row["segment_in_process"] = {**_same_steps(_steps(fast), b), "late": _late(fast)}
                row["identical_to_rate1"] = all(v["identical"] for k, v in row.items() if k.startswith("segment_")
                                                if isinstance(v, dict))
            rows.append(row)
    ours = [r for r in rows if r["identical_to_rate1"] is not None]
    goals = {}
    ok = [r["bag_player"] for r in ours if "failed" not in r["bag_player"]]
    worst = min((r["x_real_time"] for r in ok), default=None)
    failed = len(ours) - len(ok)
    goals["replay_at_least_50x_bag_player"] = {
        "value": worst, "target": ">= 50 (worst node/bag)" + (f"; {failed} run(s) failed" if failed else ""),
        "met": bool(worst is not None and worst >= 50 and not failed)}
    late = sum(r["late"] for r in ok)
    goals["no_late_message_full_replay_bag_player"] = {
        "value": late, "target": "0" + (f"; {failed} run(s) failed" if failed else ""),
        "met": late == 0 and not failed}
    worst = min(r["in_process"]["x_real_time"] for r in ours)
    goals["replay_at_least_50x_in_process"] = {
        "value": worst, "target": ">= 50 (worst node/bag; the replay command, not bag_player: information)",
        "met": worst >= 50, "information": True}
    late = sum(r["in_process"]["late"] or 0 for r in ours)
    goals["no_late_message_full_replay_in_process"] = {"value": late, "target": "0", "met": late == 0}
    same = all(r["identical_to_rate1"] for r in ours)
    goals["segment_identical_to_rate1"] = {"value": same, "target": "all", "met": same}
    return {"rows": rows, "goals": goals}


def _memory_row(node: str, bag: Path, rate: float) -> dict:
    """RSS figures of one replay of ``bag`` through ``node`` at ``rate`` (warm-up: its first 10 % of messages)."""
    r = replay(node, bag, rate)
    s = r["rss_mb"]["samples"]
    warm = next((v for n, v in s if n >= 0.1 * r["received"]), s[0][1] if s else None)
    end = s[-1][1] if s else None
    half = next((v for n, v in s if n >= 0.55 * r["received"]), None)
    return {"node": node, "rate": rate, "messages": r["received"], "expected": r["expected"],
            "data_s": r["bag_seconds"], "wall_s": r["span_s"], "msgs_per_s": r["msgs_per_s"],
            "rss_ready_mb": r["rss_mb"]["ready"], "peak_rss_at_ready_mb": r["rss_mb"]["peak_at_ready"],
            "rss_after_warmup_mb": warm,
            "rss_mid_mb": half, "rss_end_mb": end, "peak_rss_mb": r["rss_mb"]["peak"],
            "growth_after_warmup_mb": (end - warm) if end is not None and warm is not None else None,
            "rss_samples": s[::10]}


def memory() -> dict:
    """Item 5: each node at --rate 0 (saturated: the goal) and at the paced rate it keeps up with."""
    bag = long_arm_bag(OUT / "bags" / "arm_600s", 600)
    rows = [_memory_row(node, bag, 0.0) for node in MEMORY_NODES]
    rows += [_memory_row(node, bag, MEMORY_PACED_RATE[node]) for node in MEMORY_NODES]

    def worst(rate0: bool) -> float:
        return max(r["growth_after_warmup_mb"] for r in rows if r["node"] != "echo" and (r["rate"] == 0) == rate0)

    def echo(rate0: bool) -> float:
        return next(r["growth_after_warmup_mb"] for r in rows if r["node"] == "echo" and (r["rate"] == 0) == rate0)

    return {"bag": bag.name, "rows": rows,
            "goals": {"no_growth_after_warmup": {"value": worst(True), "target": "< 5 MB over 9 minutes of data",
                                                 "met": worst(True) < 5.0},
                      "growth_after_warmup_of_the_echo_node": {
                          "value": echo(True), "target": "information (the same replay through the bare rclpy node)",
                          "met": None},
                      "growth_after_warmup_paced": {
                          "value": worst(False),
                          "target": "information (ours at the paced rate: no middleware backlog; echo "
                                    f"{fmt(echo(False))} MB)", "met": None}}}


def markdown(thr: dict | None, rep: dict | None, mem: dict | None) -> str:
    """Markdown sections of items 2, 3 and 5."""
    parts = []
    if thr:
        for case in thr.get("cases", {"-": thr}).values():
            rows = []
            for sec in case.get("executors", {"-": {"nodes": case["nodes"]}}).values():
                e = sec["nodes"]["echo"]
                rows += [[n, r.get("executor", "single_threaded"), fmt(r["msgs_per_s"]),
                          fmt(r["msgs_per_s"] / e["msgs_per_s"]), fmt(r["msgs_per_cpu_s"]),
                          fmt(r["msgs_per_cpu_s"] / e["msgs_per_cpu_s"]), fmt(r["latency_p50_us"]),
                          fmt(r["latency_p99_us"]), fmt(r["busy_fraction"]), fmt(r["idle_fraction"])]
                         for n, r in sec["nodes"].items()]
            parts.append(f"### 2. Node throughput ({case['messages']:,} messages of {case['bag']} at bag_player "
                         f"--rate 0, median of {thr['repeats']} interleaved runs; x echo: the echo node on the same "
                         "executor)\n\n"
                         + table(["node", "executor", "messages/s", "x echo", "messages per CPU s", "x echo",
                                  "latency p50 us", "latency p99 us",
                                  "in callbacks (fraction of wall)", "waiting for data (fraction)"],
                                 rows))
    if rep:
        rows = []
        for r in rep["rows"]:
            if r["identical_to_rate1"] is None:
                same = "-"
            else:
                seg = r["segment_bag_player"]
                same = f"{r['segment_s']:g} s, {r['segment_steps_rate1']} steps: bag_player " + (
                    "yes" if seg["identical"] else f"NO (max diff {fmt(seg['max_abs_diff'])}, {seg['late']} late)")
            f = r["bag_player"]
            if "failed" in f:
                cells = [f"fails after {fmt(f['after_s'])} s", "-", "-"]
            else:
                late = "" if f["late"] is None else (f", {f['late']} late, {f.get('time_jumps')} time jumps, "
                                                     f"{f['corrections']}/{f['steps']} corrected")
                cells = [f"{fmt(f['x_real_time'])}x ({fmt(f['node_span_s'])} s{_runs(f)})",
                         fmt(f["cpu_us_per_message"]), f"{f['messages']}/{f['expected']}{late}"]
            rows.append([r["bag"], r["node"], *cells, same])
        head = ["bag", "node", "bag_player: x real time (node wall s)", "node CPU us per message (all threads)",
                "messages (late, time jumps, corrected steps)"]
        kinds = sorted({r["bag_player"].get("executor") or "?" for r in rep["rows"]})
        parts.append(f"### 3. Replay at --rate 0 (x real time = data s / node wall s, the fastest of "
                     f"{REPLAY_REPEATS} interleaved runs; nodes spun by the {', '.join(kinds)} executor)\n\n"
                     + table(head + ["segment at rate 0 identical to rate 1"], rows))
        rows = []
        for r in rep["rows"]:
            if "in_process" not in r:
                continue
            f, g = r["in_process"], r["segment_in_process"]
            rows.append([r["bag"], r["node"], f"{fmt(f['x_real_time'])}x ({fmt(f['wall_s'])} s{_runs(f)})",
                         f"{f['messages']}/{f['expected']}, {f['late']} late, {f['time_jumps']} time jumps, "
                         f"{f['corrections']}/{f['steps']} corrected",
                         f"{r['segment_s']:g} s, {g['steps']} steps: " + (
                             "yes" if g["identical"] else f"NO (max diff {fmt(g['max_abs_diff'])})")])
        if rows:
            parts.append("In one process (`replay NODE BAG`: the bag read and deserialised in the node's process "
                         "and handed to its subscription callbacks; x real time = data s / wall s of that loop, "
                         f"the fastest of {REPLAY_REPEATS} interleaved runs)"
                         "\n\n" + table(["bag", "node", "x real time (wall s)",
                                          "messages (late, time jumps, corrected steps)",
                                          "segment identical to bag_player at rate 1"], rows))
    if mem:
        rows = [[r["node"], "0 (as fast as possible)" if r["rate"] == 0 else f"{r['rate']:g}",
                 f"{r['messages']:,}", fmt(r["data_s"]), fmt(r["msgs_per_s"]), fmt(r["rss_ready_mb"]),
                 fmt(r["rss_after_warmup_mb"]), fmt(r["rss_end_mb"]),
                 f"{fmt(r['peak_rss_mb'])} ({fmt(r['peak_rss_at_ready_mb'])} at start-up)",
                 fmt(r["growth_after_warmup_mb"])] for r in mem["rows"]]
        parts.append(f"### 5. Memory ({mem['bag']}: 10 minutes of data through bag_player, at --rate 0 and at a "
                     "rate the node keeps up with; warm-up: the first 10 % of the messages)\n\n"
                     + table(
            ["node", "bag_player --rate", "messages", "data s", "messages/s", "RSS ready MB", "RSS after warm-up MB",
             "RSS end MB", "peak RSS MB", "growth after warm-up MB"], rows))
    return "\n\n".join(parts) + "\n"


if __name__ == "__main__":
    what = sys.argv[1:] or ["throughput"]
    thr = throughput(int(os.environ.get("REPEATS", "1"))) if "throughput" in what else None
    rep = replay_speed() if "replay" in what else None
    mem = memory() if "memory" in what else None
    print(markdown(thr, rep, mem))
    print(json.dumps({k: v["goals"] for k, v in (("thr", thr), ("rep", rep), ("mem", mem)) if v}, indent=1))
