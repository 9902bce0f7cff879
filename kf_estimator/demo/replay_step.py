"""Step 3 of the main job: the robot-arm validation bag replayed into each estimator node.

bag_player -> node -> bag_recorder, three processes per replay, in lanes that each have their
own ROS domain and recorder.
"""
from __future__ import annotations

import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import yaml

from ..model.model_file import load_model
from .job import ARMAX_FORGETTING, ARMAX_ORDERS, CORRECTION_EVERY, ROBOT_TS, SPEED, SPEED_NAME, TORQUE, Job, StepFailed
from .processes import Background, ros_env, run_process, start_process, tail, wait_idle


@dataclass(frozen=True)
class FilterSpec:
    """One row of the seed-000 table: label, node executable (module under kf_estimator.nodes),
    factory kind, model name (from step 2), prediction period (s; None: the model's Ts),
    options (the same for the node's parameters and the offline core), and whether the row
    is replayed through its node (else only run offline on the core)."""

    key: str
    label: str
    node: str
    kind: str
    model: str
    period: float | None
    options: dict[str, Any]
    replay: bool = True


def filter_specs(job: Job) -> list[FilterSpec]:
    """The filters of the seed-000 table, on the models identified in step 2.

    KF: the continuous order-7 model with its identified noise (G = K, Q = R = N = NV, the seed's
    ``kalman(ss(A,[B G],C,[D H]),Q,R,N)``), sampled at 5 ms. EKF / UKF / PF: the discrete order-7
    model with the seed's state noise covariance K NV K' (Q = NV on G = K) and R = NV,
    uncorrelated. PF: 1000 particles, P0 = 1e-4 I (the particles' initial spread; with the
    default identity, C ~ -852 spreads them by hundreds of rad/s and they collapse onto one).
    ARMAX: recursive [na nb nc nk] = ARMAX_ORDERS, lambda = 0.999, initialised from the batch
    ARMAX of the estimation bag (with a correction every 10 steps its RLS cannot update, so it
    runs on that initial model). BJ and grey-box KF rows: offline core only.
    """
    nv = _noise_variance(job.models["seed000_linsys2"])
    n = load_model(job.models["seed000_linsys2"]).n
    seed_noise = {"Q": [nv], "R": [nv]}
    return [
        FilterSpec("kf", "KF (ss7 continuous)", "kalman_node", "kalman", "seed000_linsys1", ROBOT_TS, {}),
        FilterSpec("ekf", "EKF (ss7 discrete)", "ekf_node", "ekf", "seed000_linsys2", None, dict(seed_noise)),
        FilterSpec("ukf", "UKF (ss7 discrete)", "ukf_node", "ukf", "seed000_linsys2", None, dict(seed_noise)),
        FilterSpec("pf", "PF 1000 particles (ss7 discrete)", "pf_node", "pf", "seed000_linsys2", None,
                   dict(seed_noise, particles=1000, seed=0, P0=[1e-4] * n)),
        FilterSpec("armax", f"ARMAX RLS {ARMAX_ORDERS} + TVKF", "armax_rls_node", "armax", "seed000_armax", None,
                   {"orders": list(ARMAX_ORDERS), "forgetting_factor": ARMAX_FORGETTING}),
        FilterSpec("kf_bj", "KF (BJ [5 3 3 5 1] as ss)", "kalman_node", "kalman", "seed000_bj", None, {},
                   replay=False),
        FilterSpec("kf_grey", "KF (grey box, continuous)", "kalman_node", "kalman", "seed000_greybox", ROBOT_TS, {},
                   replay=False),
    ]


def _noise_variance(path: Path) -> float:
    model = load_model(path)
    if model.noise_variance is not None:
        return float(model.noise_variance[0, 0])
    return float(model.noise().R[0, 0])


def node_name(job: Job, spec: FilterSpec, every: int) -> str:
    """The ROS node name of one replay (``kfdemo<pid>_kf_every10``): every run has its own topics."""
    return f"{job.tag}_{spec.key}_every{every}"


def lane_namespace(job: Job, lane: int) -> str:
    """Where a lane's player publishes the bag's topics (``/kfdemo<pid>_lane0/robot_arm/...``)."""
    return f"/{job.tag}_lane{lane}"


def node_topics(name: str) -> list[str]:
    """The node topics recorded for the fits and plots."""
    base = f"/{name}"
    return [f"{base}/predicted/{SPEED_NAME}", f"{base}/innovation/{SPEED_NAME}",
            f"{base}/innovation_std/{SPEED_NAME}", f"{base}/state"]


def write_params(job: Job, spec: FilterSpec, every: int, ns: str) -> Path:
    """The node's ROS 2 params file for one replay.

    Lossless: reliable keep-all QoS (``bag_player --rate 0`` publishes as fast as the
    subscribers acknowledge). The node's default reorder window and per-topic watermark put
    the two topics back in stamp order whatever their relative delivery delay.
    """
    params: dict[str, Any] = {
        "model_file": str(job.models[spec.model]),
        "inputs": [ns + TORQUE], "outputs": [ns + SPEED], "correction_every": every,
        "qos": "reliable", "qos_depth": 0, "diagnostics_period": 5.0,
    }
    if spec.period is not None:
        params["prediction_period"] = spec.period
    for key, value in spec.options.items():
        params[key] = [float(v) for v in value] if isinstance(value, list) else value
    path = job.results / "params" / f"{spec.key}_every{every}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}, sort_keys=False))
    return path


@dataclass
class Replay:
    """One replay: the bag its outputs were recorded into, the node's name and exit summary,
    the player's summary, wall time and its phases."""

    spec: FilterSpec
    every: int
    name: str
    bag: Path
    node_summary: str
    player_summary: str
    seconds: float
    phases: dict[str, float] = field(default_factory=dict)


def _wait_for(bg: Background, needles: Sequence[str], others: Sequence[Background], timeout: float) -> None:
    """Wait until the log of ``bg`` holds every needle; RuntimeError if a process exits first or on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = bg.text()
        if all(n in text for n in needles):
            return
        for p in (bg, *others):
            if not p.alive():
                raise RuntimeError(f"{p.name} exited early (status {p.proc.returncode}):\n{tail(p.log)}")
        time.sleep(0.05)
    missing = [n for n in needles if n not in bg.text()]
    raise RuntimeError(f"{bg.name}: not {missing} after {timeout:g} s")


def _summary_count(summary: str, key: str) -> int | None:
    for item in summary.split():
        if item.startswith(key + "="):
            return int(item.split("=", 1)[1])
    return None


def replay_once(job: Job, spec: FilterSpec, every: int, env: dict[str, str], rec: Background,
                bag: Path, ns: str) -> Replay:
    """Node + bag_player --rate 0 (two processes) on the robot-arm validation bag; the lane's
    bag_recorder ``rec`` (a third, long-lived process) records the node's topics into ``bag``.

    The player starts once the recorder subscribed to every topic of the node.
    """
    t0 = time.monotonic()
    name = node_name(job, spec, every)
    params = write_params(job, spec, every, ns)
    remap = [f"{t}:={ns}{t}" for t in (TORQUE.split(":")[0], SPEED.split(":")[0])]
    phases: dict[str, float] = {}

    def phase(label: str) -> None:
        phases[label] = time.monotonic() - t0 - sum(phases.values())

    node = start_process(job, f"replay_{name}_{spec.node}",
                         [job.python, "-m", f"kf_estimator.nodes.{spec.node}", "--ros-args",
                          "-r", f"__node:={name}", "--params-file", params], env)
    try:
        _wait_for(rec, [f"recording {t} " for t in node_topics(name)], [node], timeout=90.0)
        phase("start")
        player_log = run_process(job, "replay", f"replay_{name}_player",
                                 [job.python, "-m", "kf_estimator.tools.bag_player", job.bags["robot_arm_validation"],
                                  "--rate", "0", "--wait-timeout", "90", "--remap", *remap], timeout=300, env=env)
        phase("play")
        wait_idle([node], window=1.2)
        phase("drain")
        node_code = node.stop()
        phase("stop")
    finally:
        if node.alive():
            node.stop(timeout=5.0)
    if node_code != 0:
        raise RuntimeError(f"{spec.node} exited {node_code}:\n{tail(node.log)}")
    summary = [line for line in node.text().splitlines() if line.startswith(f"{spec.node}: received=")]
    summary_line = summary[-1] if summary else ""
    sent = [line for line in player_log.read_text().splitlines() if "sent" in line]
    return Replay(spec, every, name, bag, summary_line, sent[0] if sent else "", time.monotonic() - t0, phases)


def step_replay(job: Job, parallel: int = 1) -> None:
    """Every filter at every correction rate. ``parallel`` lanes, each in its own ROS domain with
    one bag_recorder (recording the topics of every node of the lane); replays of a lane run
    one after the other."""
    runs = [(spec, every) for spec in filter_specs(job) if spec.replay for every in CORRECTION_EVERY]
    lanes = [runs[i::parallel] for i in range(parallel)]
    base = 120 + os.getpid() % 50 * 2
    failures: list[str] = []

    def lane(i: int, items: list[tuple[FilterSpec, int]]) -> None:
        env = ros_env(base + i)
        bag = job.results / "replay" / f"lane{i}"
        if bag.exists():
            shutil.rmtree(bag)
        bag.parent.mkdir(parents=True, exist_ok=True)
        topics = [t for spec, every in items for t in node_topics(node_name(job, spec, every))]
        rec = start_process(job, f"replay_lane{i}_recorder",
                            [job.python, "-m", "kf_estimator.tools.bag_recorder", bag, "--topics", *topics], env)
        try:
            for spec, every in items:
                job.say(f"replay {spec.label}, correction every {every}: bag_player -> {spec.node}"
                        f" -> bag_recorder (domain {base + i})")
                if not rec.alive():
                    failures.append(f"bag_recorder of lane {i} exited early:\n{tail(rec.log)}")
                    return
                try:
                    r = replay_once(job, spec, every, env, rec, bag, lane_namespace(job, i))
                except (RuntimeError, TimeoutError, StepFailed) as exc:
                    failures.append(f"{spec.node} (correction_every {every}): {exc}")
                    continue
                job.replays[(spec.key, every)] = r
                job.say(f"replay {spec.label}, every {every}: {r.seconds:.1f} s; {r.node_summary}")
            wait_idle([rec], window=1.0)
        finally:
            code = rec.stop()
        if code != 0:
            failures.append(f"bag_recorder of lane {i} exited {code}:\n{tail(rec.log)}")

    with ThreadPoolExecutor(max_workers=parallel) as pool:
        list(pool.map(lambda a: lane(*a), list(enumerate(lanes))))
    for (key, every), r in job.replays.items():
        late, rejected = _summary_count(r.node_summary, "late"), _summary_count(r.node_summary, "rejected")
        if late != 0 or rejected != 0:
            failures.append(f"{r.spec.node} (correction_every {every}): late={late} rejected={rejected} "
                            f"(every message should have been used): {r.node_summary}")
    if failures:
        raise StepFailed("replay", "\n".join(failures))

