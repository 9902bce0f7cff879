"""``demo``: the main job - both seeds end to end, from the bags in ``bags/`` to fit tables and plots.

Steps (each a separate process where the story says so; progress on stderr)::

    bags      check the demo bags (share/kf_estimator/bags or <repo>/bags; regenerated with
              make_demo_bags into <results>/bags when missing); --quick: the first seconds
              of each, cut into <results>/quick_bags
    identify  seed 000 (robot arm): ss order 7 continuous and discrete (N4SID horizons
              15 39 39), BJ [5 3 3 5 1] (as state space), the robot_arm_flexible grey box and
              a batch ARMAX (initialises the recursive ARMAX node); seed 001 (UAV): the
              uav_lateral grey box on PRBS 1 + 2 with coherence, order sweep and 500 Monte-Carlo
              models; one ``identify`` process each, two at a time -> <results>/models/*.yaml,
              <results>/identification/<name>/ (report)  [--skip-identification: earlier models]
    replay    the robot-arm validation bag, bag_player --rate 0 -> each estimator node (kalman,
              ekf, ukf, pf with 1000 particles, armax_rls) at correction_every 1 and 10 ->
              bag_recorder; player, node and recorder are separate processes; two lanes, each
              in its own ROS domain  [--skip-nodes]
    fits      read the recorded bags (rosbags): MATLAB fit % per filter and rate, next to the
              offline core (kf_estimator.estimators.multirate.run) on the same bag
    uav       the seed-001 Kalman study (:mod:`kf_estimator.demo.uav_kalman`, core only)
    report    PNG plots (:mod:`kf_estimator.demo.plots`); summary <results>/summary.md and
              <results>/results.json (:mod:`kf_estimator.demo.summary`)

Exit status: 0 when every step succeeded, 1 when one failed (its name and the tail of its
log are printed), 2 for a bad command line. Logs of every process: <results>/logs/.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import yaml

from ..data.bag_reader import read_series
from ..identification.metrics import fit_percent
from ..model.model_file import load_model
from ..share import share_path

REPO = Path(__file__).resolve().parents[2]
PROG = "demo"
BAG_NAMES = ("robot_arm_estimation", "robot_arm_validation", "uav_prbs1", "uav_prbs2", "uav_prbs3")
TORQUE = "/robot_arm/motor_torque:wrench.torque.z"
SPEED = "/robot_arm/joint_states:velocity[0]"
SPEED_NAME = "joint_states_velocity_0"
UAV_INPUT = "/uav/setpoint:point.y"
UAV_OUTPUTS = ("/uav/position:point.y", "/uav/imu:linear_acceleration.y@world")
ROBOT_TS = 0.005
#: prediction steps between corrections of the two replays (seed 000: 1-step and 10-step)
CORRECTION_EVERY = (1, 10)
#: seconds of each bag kept by --quick
QUICK_SECONDS = {"robot_arm_estimation": 5.0, "robot_arm_validation": 4.0,
                 "uav_prbs1": 40.0, "uav_prbs2": 40.0, "uav_prbs3": 30.0}
MONTE_CARLO = 500
QUICK_MONTE_CARLO = 40
#: ARMAX orders [na, nb, nc, nk] of the recursive estimator on the robot arm
ARMAX_ORDERS = [2, 2, 1, 1]
ARMAX_FORGETTING = 0.999


class StepFailed(RuntimeError):
    """A step of the job failed; ``step`` names it, the message says why."""

    def __init__(self, step: str, message: str) -> None:
        super().__init__(message)
        self.step = step


# -- job state ------------------------------------------------------------------------------
@dataclass
class Job:
    """Paths, options and everything the steps hand on to each other."""

    results: Path
    quick: bool
    python: str = sys.executable
    bags: dict[str, Path] = field(default_factory=dict)
    models: dict[str, Path] = field(default_factory=dict)
    identification: dict[str, dict[str, Any]] = field(default_factory=dict)
    replays: dict[tuple[str, int], "Replay"] = field(default_factory=dict)
    table: list[dict[str, Any]] = field(default_factory=list)
    uav: Any = None
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    plots: dict[str, Path] = field(default_factory=dict)
    started: float = field(default_factory=time.monotonic)
    #: prefix of this run's ROS node names and topic namespaces (other ROS users on the machine
    #: may share a domain id: measured, a test replaying the same bag on the same topics did)
    tag: str = field(default_factory=lambda: f"kfdemo{os.getpid()}")

    @property
    def logs(self) -> Path:
        return self.results / "logs"

    def say(self, text: str) -> None:
        """One progress line on stderr with the elapsed time."""
        print(f"[{PROG} {time.monotonic() - self.started:6.1f} s] {text}", file=sys.stderr, flush=True)


# -- processes ----------------------------------------------------------------------------
def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
    except OSError:
        return "(no log)"
    return "\n".join("    " + line for line in text[-lines:])


def run_process(job: Job, step: str, name: str, cmd: Sequence[str], timeout: float,
                env: dict[str, str] | None = None) -> Path:
    """Run ``cmd`` to completion with stdout+stderr in <logs>/<name>.log; StepFailed unless it exits 0."""
    log = job.logs / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w", encoding="utf-8") as fh:
        fh.write("$ " + " ".join(map(str, cmd)) + "\n")
        fh.flush()
        try:
            proc = subprocess.run(list(map(str, cmd)), stdout=fh, stderr=subprocess.STDOUT, cwd=REPO,
                                  env=env, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise StepFailed(step, f"{name}: no result after {timeout:g} s (log {log}):\n{_tail(log)}") from None
    if proc.returncode != 0:
        raise StepFailed(step, f"{name} exited with status {proc.returncode} (log {log}):\n{_tail(log)}")
    return log


@dataclass
class Background:
    """A started process with its log file."""

    name: str
    proc: subprocess.Popen
    log: Path
    fh: Any
    interrupted: bool = False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def text(self) -> str:
        if not self.fh.closed:
            self.fh.flush()
        return self.log.read_text(encoding="utf-8", errors="replace")

    def interrupt(self) -> None:
        """Send SIGINT once (a second one could land while the process shuts down)."""
        if self.alive() and not self.interrupted:
            self.proc.send_signal(signal.SIGINT)
            self.interrupted = True

    def stop(self, timeout: float = 20.0) -> int:
        """SIGINT, then wait (SIGKILL after ``timeout`` s); the exit status."""
        self.interrupt()
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(timeout=5.0)
        self.fh.close()
        return code


def start_process(job: Job, name: str, cmd: Sequence[str], env: dict[str, str]) -> Background:
    """Start ``cmd`` in the background, output in <logs>/<name>.log."""
    log = job.logs / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    fh = open(log, "w", encoding="utf-8")
    fh.write("$ " + " ".join(map(str, cmd)) + "\n")
    fh.flush()
    proc = subprocess.Popen(list(map(str, cmd)), stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, env=env)
    return Background(name, proc, log, fh)


def _main_thread_running(pid: int) -> bool:
    """True when the process's main thread is running or runnable (Linux /proc state 'R')."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return text[text.rindex(")") + 2] == "R"


def wait_idle(procs: Sequence[Background], window: float = 0.6, timeout: float = 120.0) -> None:
    """Wait until every process's main thread was seen running in at most 2 of the samples
    taken every 30 ms over ``window`` s (done with its backlog), or has exited; bounded."""
    deadline = time.monotonic() + timeout
    samples = max(int(window / 0.03), 5)
    while time.monotonic() < deadline:
        busy = [0] * len(procs)
        for _ in range(samples):
            for i, p in enumerate(procs):
                busy[i] += p.alive() and _main_thread_running(p.proc.pid)
            time.sleep(0.03)
        if all(b <= 2 for b in busy):
            return
    raise TimeoutError(f"{', '.join(p.name for p in procs)} still busy after {timeout:g} s")


def ros_env(domain: int) -> dict[str, str]:
    """The environment of the ROS processes of one replay: its own domain, localhost only."""
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


# -- step 1: bags -------------------------------------------------------------------------
def step_bags(job: Job) -> None:
    """Locate the demo bags (regenerating missing ones); --quick: trimmed copies."""
    src = share_path("bags")
    missing = [n for n in BAG_NAMES if not (src / n / "metadata.yaml").is_file()]
    if missing:
        out = job.results / "bags"
        job.say(f"bags {', '.join(missing)} not in {src}: regenerating all into {out}")
        run_process(job, "bags", "make_demo_bags", [job.python, "-m", "kf_estimator.demo.make_bags", "--out", out],
                    timeout=300)
        src = out
    for name in BAG_NAMES:
        job.bags[name] = src / name
    if job.quick:
        from .bag_trim import trim_bag

        for name in BAG_NAMES:
            dst = job.results / "quick_bags" / name
            count = trim_bag(job.bags[name], dst, QUICK_SECONDS[name])
            job.bags[name] = dst
            job.say(f"quick: {name} cut to its first {QUICK_SECONDS[name]:g} s ({count} messages)")


# -- step 2: identification -----------------------------------------------------------------
@dataclass(frozen=True)
class Identification:
    """One ``identify`` run: model name, data, method options."""

    name: str
    data: tuple[str, ...]
    validation: str
    io: tuple[str, ...]
    options: tuple[str, ...]
    description: str


def identifications(quick: bool) -> list[Identification]:
    """The identify runs of the job, in the order of the tables.

    ``quick``: the subspace estimate without the prediction-error refinement, fewer Monte-Carlo
    models and no order sweep.
    """
    arm = ("--input", TORQUE, "--output", SPEED)
    uav = ("--input", UAV_INPUT, "--output", UAV_OUTPUTS[0], "--output", UAV_OUTPUTS[1])
    ss = ("--method", "ss", "--order", "7", "--horizon", "15", "39", "39") + (("--no-pem",) if quick else ())
    mc = str(QUICK_MONTE_CARLO if quick else MONTE_CARLO)
    grey_uav = ("--method", "grey", "--structure", "uav_lateral", "--uncertainty", "--monte-carlo", mc)
    est, val = ("robot_arm_estimation",), "robot_arm_validation"
    return [
        Identification("seed000_linsys1", est, val, arm, ss + ("--domain", "continuous"),
                       "ss order 7, continuous (seed 000 linsys1)"),
        Identification("seed000_linsys2", est, val, arm, ss + ("--domain", "discrete"),
                       "ss order 7, discrete (seed 000 linsys2)"),
        Identification("seed000_greybox", est, val, arm, ("--method", "grey", "--structure", "robot_arm_flexible"),
                       "robot_arm_flexible grey box"),
        Identification("seed000_bj", est, val, arm, ("--method", "bj", "--orders", "5", "3", "3", "5", "1"),
                       "BJ [5 3 3 5 1] as state space"),
        Identification("seed000_armax", est, val, arm, ("--method", "armax", "--orders", *map(str, ARMAX_ORDERS)),
                       f"batch ARMAX {ARMAX_ORDERS} (initialises the recursive ARMAX node)"),
        Identification("seed001_uav_lateral", ("uav_prbs1", "uav_prbs2"), "uav_prbs3", uav,
                       grey_uav + (() if quick else ("--order-sweep",)), "UAV lateral grey box (seed 001)"),
    ]


def _identify_cmd(job: Job, ident: Identification) -> list[str]:
    """The identify command line; the report (figures and summary.json) on full runs only."""
    data = [a for name in ident.data for a in ("--data", str(job.bags[name]))]
    cmd = [job.python, "-m", "kf_estimator.identification.cli", *data,
           "--validation-data", str(job.bags[ident.validation]), *ident.io, *ident.options,
           "--name", ident.name, "--out", str(job.results / "models" / f"{ident.name}.yaml")]
    if not job.quick:
        cmd += ["--report", str(job.results / "identification" / ident.name)]
    return cmd


def step_identify(job: Job, parallel: int = 2, timeout: float = 900.0) -> None:
    """All identify runs, ``parallel`` processes at a time; reads each summary.json."""
    # longest first (measured): the PEM of the continuous ss model on full runs, the grey box on quick
    # ones, then the UAV grey box with its Monte-Carlo models
    declared = identifications(job.quick)
    longest = ("seed000_greybox" if job.quick else "seed000_linsys1", "seed001_uav_lateral")
    todo = sorted(declared, key=lambda r: (r.name not in longest, r.name != longest[0]))
    running: list[tuple[Identification, subprocess.Popen, Any, float]] = []
    failures = []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    while todo or running:
        while todo and len(running) < parallel:
            ident = todo.pop(0)
            log = job.logs / f"identify_{ident.name}.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            fh = open(log, "w", encoding="utf-8")
            cmd = _identify_cmd(job, ident)
            fh.write("$ " + " ".join(cmd) + "\n")
            fh.flush()
            job.say(f"identify {ident.name}: {ident.description}")
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, env=env)
            running.append((ident, proc, fh, time.monotonic()))
        time.sleep(0.2)
        for item in list(running):
            ident, proc, fh, t0 = item
            code = proc.poll()
            if code is None and time.monotonic() - t0 > timeout:
                proc.kill()
                code = proc.wait()
                fh.write(f"\n[{PROG}] killed after {timeout:g} s\n")
            if code is None:
                continue
            fh.close()
            running.remove(item)
            log = job.logs / f"identify_{ident.name}.log"
            if code != 0:
                failures.append(f"{ident.name} exited with status {code} (log {log}):\n{_tail(log)}")
                continue
            job.models[ident.name] = job.results / "models" / f"{ident.name}.yaml"
            summary = job.results / "identification" / ident.name / "summary.json"
            job.identification[ident.name] = json.loads(summary.read_text()) if summary.is_file() else {}
            job.identification[ident.name]["_description"] = ident.description
            job.identification[ident.name]["_seconds"] = time.monotonic() - t0
            job.say(f"identify {ident.name}: done in {time.monotonic() - t0:.1f} s")
    if failures:
        raise StepFailed("identify", "\n".join(failures))
    # the tables follow identifications(), not the order in which the processes happened to finish
    order = [ident.name for ident in declared]
    job.models = {k: job.models[k] for k in order if k in job.models} | job.models
    job.identification = {k: job.identification[k] for k in order if k in job.identification} | job.identification


def shipped_models(job: Job) -> None:
    """--skip-identification: the models of an earlier run in <results>/models, else the shipped ones."""
    for ident in identifications(job.quick):
        mine = job.results / "models" / f"{ident.name}.yaml"
        if mine.is_file():
            job.models[ident.name] = mine
        elif _SHIPPED[ident.name]:
            job.models[ident.name] = share_path("config", "models", _SHIPPED[ident.name])
        else:
            raise StepFailed("models", f"no model '{ident.name}' in {job.results / 'models'} and none shipped: "
                                       "run without --skip-identification once")
        summary = job.results / "identification" / ident.name / "summary.json"
        if mine.is_file() and summary.is_file():
            job.identification[ident.name] = json.loads(summary.read_text())
            job.identification[ident.name]["_description"] = ident.description
    job.notes.append("identification skipped: models from " + ", ".join(
        sorted({os.path.relpath(p.parent, REPO) for p in job.models.values()})))


_SHIPPED = {"seed001_uav_lateral": "seed001_uav_lateral.yaml", "seed000_linsys1": "seed000_linsys1_continuous.yaml",
            "seed000_linsys2": "seed000_linsys2.yaml", "seed000_bj": "seed000_bj_ss.yaml",
            "seed000_greybox": "seed000_greybox_continuous.yaml", "seed000_armax": None}


# -- step 3: node replays -------------------------------------------------------------------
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


def bag_seconds(bag: Path) -> float:
    """Duration of a rosbag2 recording in seconds (rosbags)."""
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        return reader.duration * 1e-9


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
                raise RuntimeError(f"{p.name} exited early (status {p.proc.returncode}):\n{_tail(p.log)}")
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
        raise RuntimeError(f"{spec.node} exited {node_code}:\n{_tail(node.log)}")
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
    from concurrent.futures import ThreadPoolExecutor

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
                    failures.append(f"bag_recorder of lane {i} exited early:\n{_tail(rec.log)}")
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
            failures.append(f"bag_recorder of lane {i} exited {code}:\n{_tail(rec.log)}")

    with ThreadPoolExecutor(max_workers=parallel) as pool:
        list(pool.map(lambda a: lane(*a), list(enumerate(lanes))))
    for (key, every), r in job.replays.items():
        late, rejected = _summary_count(r.node_summary, "late"), _summary_count(r.node_summary, "rejected")
        if late != 0 or rejected != 0:
            failures.append(f"{r.spec.node} (correction_every {every}): late={late} rejected={rejected} "
                            f"(every message should have been used): {r.node_summary}")
    if failures:
        raise StepFailed("replay", "\n".join(failures))


# -- step 4: fits -----------------------------------------------------------------------------
@dataclass
class Recorded:
    """A replay's recorded series on the measured stamps: t (s from the bag start), measured y,
    predicted y, innovation (NaN when not corrected) and innovation std."""

    t: np.ndarray
    y: np.ndarray
    y_pred: np.ndarray
    innovation: np.ndarray
    innovation_std: np.ndarray
    steps_ahead: np.ndarray


def read_replay(job: Job, r: Replay) -> Recorded:
    """The recorded node outputs matched by header stamp to the measured output of the validation bag."""
    measured = read_series(job.bags["robot_arm_validation"], [SPEED])[0]
    base = f"/{r.name}"
    pred, innov, std = read_series(r.bag, [f"{base}/predicted/{SPEED_NAME}:velocity[0]",
                                           f"{base}/innovation/{SPEED_NAME}:velocity[0]",
                                           f"{base}/innovation_std/{SPEED_NAME}:velocity[0]"])
    common, i_m, i_p = np.intersect1d(measured.t_ns, pred.t_ns, return_indices=True)
    if len(common) != len(measured.t_ns) or len(pred.t_ns) != len(measured.t_ns):
        raise StepFailed("fits", f"{r.spec.node} (every {r.every}): {len(pred.t_ns)} predictions recorded in "
                                 f"{r.bag}, {len(common)} of them on the {len(measured.t_ns)} measured stamps "
                                 "(expected one per measurement)")
    e = np.full(len(common), np.nan)
    _c, i_c, i_e = np.intersect1d(common, innov.t_ns, return_indices=True)
    e[i_c] = innov.values[i_e]
    _c, i_c2, i_s = np.intersect1d(common, std.t_ns, return_indices=True)
    s = np.full(len(common), np.nan)
    s[i_c2] = std.values[i_s]
    k = np.arange(len(common))
    return Recorded(t=(common - measured.t_ns[0]) * 1e-9, y=measured.values[i_m], y_pred=pred.values[i_p],
                    innovation=e, innovation_std=s, steps_ahead=np.where(k == 0, 0, (k - 1) % r.every + 1))


def core_trace(job: Job, spec: FilterSpec, every: int, data: Any) -> Any:
    """The offline core run of ``spec`` on ``data`` (:func:`kf_estimator.estimators.multirate.run`)
    with the NIS divergence guard the nodes run, so the node and core columns are one computation."""
    from ..estimators.factory import build_estimator
    from ..estimators.guard import NISGuard
    from ..estimators.multirate import run

    if spec.kind == "armax":
        from ..estimators import armax_tvkf  # noqa: F401  (registers the "armax" kind)
    model = load_model(job.models[spec.model])
    estimator = build_estimator(spec.kind, model, spec.period, **spec.options)
    return run(estimator, data.u, data.y, correction_every=every, guard=NISGuard())


def _from_trace(data: Any, trace: Any, every: int) -> Recorded:
    return Recorded(t=data.t - data.t0, y=data.y[:, 0], y_pred=trace.y_pred[:, 0],
                    innovation=trace.innovation[:, 0], innovation_std=np.sqrt(np.clip(trace.S_diag[:, 0], 0, None)),
                    steps_ahead=np.where(trace.steps_ahead == 0, every, trace.steps_ahead))


def step_fits(job: Job) -> dict[tuple[str, int], Recorded]:
    """The seed-000 table: MATLAB fit % of the published predictions per filter and rate, from the
    recorded bags (nodes) and from the offline core on the same bag (the cross-check)."""
    from ..data.bag_reader import read_bag

    data = read_bag(job.bags["robot_arm_validation"], [TORQUE], [SPEED])
    recorded: dict[tuple[str, int], Recorded] = {}
    for spec in filter_specs(job):
        row: dict[str, Any] = {"key": spec.key, "label": spec.label, "node": spec.node, "model": spec.model,
                               "replayed": spec.replay}
        for every in CORRECTION_EVERY:
            core = _from_trace(data, core_trace(job, spec, every, data), every)
            row[f"core_{every}"] = float(fit_percent(core.y, core.y_pred)[0])
            rec = core
            replay = job.replays.get((spec.key, every))
            if replay is not None:
                rec = read_replay(job, replay)
                row[f"fit_{every}"] = float(fit_percent(rec.y, rec.y_pred)[0])
                row[f"samples_{every}"] = int(len(rec.y))
            if every > 1:
                far = rec.steps_ahead == every
                row[f"fit_{every}_only"] = float(fit_percent(rec.y[far], rec.y_pred[far])[0])
            recorded[(spec.key, every)] = rec
        job.table.append(row)
    return recorded


def seed000_table(rows: Sequence[dict[str, Any]]) -> str:
    """The printed seed-000 table (markdown): node fits from the recorded bags, core fits offline."""
    lines = ["| filter (node, model) | 1-step fit % | 10-step fit % (correct every 10) | "
             "fit % of the 10-step-ahead samples | core 1-step % | core 10-step % |",
             "|---|---:|---:|---:|---:|---:|"]

    def f(x: Any) -> str:
        return "-" if x is None else f"{x:.2f}"

    for r in rows:
        where = r["node"] if r.get("replayed") else "offline core only"
        lines.append(f"| {r['label']} ({where}, {r['model']}) | {f(r.get('fit_1'))} | {f(r.get('fit_10'))} | "
                     f"{f(r.get('fit_10_only'))} | {f(r.get('core_1'))} | {f(r.get('core_10'))} |")
    return "\n".join(lines)


# -- step 5: UAV study --------------------------------------------------------------------------
def step_uav(job: Job) -> None:
    """The seed-001 Kalman study on the identified uav_lateral model."""
    from . import uav_kalman

    model = load_model(job.models["seed001_uav_lateral"])
    job.uav = uav_kalman.study(
        model, job.bags["uav_prbs3"], [job.bags["uav_prbs1"], job.bags["uav_prbs2"]],
        initial_count=uav_kalman.INITIAL_COUNT, progress=lambda m: job.say(f"uav: {m}"))


# -- runner -------------------------------------------------------------------------------------
def default_results() -> Path:
    """<repo>/results when running from a source tree (setup.py next to the package), else ./results."""
    return REPO / "results" if (REPO / "setup.py").is_file() else Path.cwd() / "results"


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[2:]))
    ap.add_argument("--results", type=Path, default=default_results(), metavar="DIR",
                    help="folder for models, reports, recorded bags, plots and summary.md "
                         "(default: <repo>/results in a source tree, else ./results)")
    ap.add_argument("--quick", action="store_true",
                    help="shortened run: the first seconds of each bag, fewer Monte-Carlo models (for the test)")
    ap.add_argument("--skip-identification", action="store_true",
                    help="use the models of an earlier run in DIR/models (else the shipped config/models)")
    ap.add_argument("--skip-nodes", action="store_true",
                    help="no node replays (the seed-000 table then has the offline core's fits only)")
    ap.add_argument("--parallel", type=int, default=2, metavar="N",
                    help="identify runs at a time (default 2, one per core)")
    ap.add_argument("--replay-parallel", type=int, default=2, metavar="N",
                    help="node replay lanes at a time, each in its own ROS domain with its own recorder "
                         "(default 2: measured 98 s -> 51 s for the quick run's ten replays on 2 cores)")
    args = ap.parse_args(list(argv))
    results = args.results.resolve()
    shipped = share_path("config").resolve()
    if results == shipped or shipped in results.parents or results in shipped.parents:
        ap.error(f"--results {args.results}: must not be or contain the shipped config folder {shipped}")
    if args.parallel < 1 or args.replay_parallel < 1:
        ap.error("--parallel and --replay-parallel must be >= 1")
    args.results = results
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``demo``; the exit status."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    job = Job(results=args.results, quick=args.quick)
    job.results.mkdir(parents=True, exist_ok=True)
    from . import plots, summary

    steps: list[tuple[str, Callable[[], Any]]] = [("bags", lambda: step_bags(job))]
    if args.skip_identification:
        steps.append(("models", lambda: shipped_models(job)))
    else:
        steps.append(("identify", lambda: step_identify(job, args.parallel)))
    recorded: dict = {}
    if not args.skip_nodes:
        steps.append(("replay", lambda: step_replay(job, args.replay_parallel)))
    steps.append(("fits", lambda: recorded.update(step_fits(job))))
    steps.append(("uav", lambda: step_uav(job)))
    steps.append(("report", lambda: plots.write_all(job, recorded)))
    printed: list[str] = []
    steps.append(("summary", lambda: (summary.write_summary(job), printed.append(summary.printed_report(job)))))
    job.say(f"main job{' (quick)' if job.quick else ''}: results in {job.results}")
    for i, (name, fn) in enumerate(steps, 1):
        job.say(f"step {i}/{len(steps)}: {name}")
        t0 = time.monotonic()
        try:
            fn()
        except StepFailed as exc:
            job.say(f"FAILED step '{exc.step}': {exc}")
            return 1
        except Exception as exc:  # any other failure still names the step
            job.say(f"FAILED step '{name}': {type(exc).__name__}: {exc}")
            return 1
        job.timings[name] = time.monotonic() - t0
        job.say(f"step {name}: done in {job.timings[name]:.1f} s")
    print(printed[0])
    job.say(f"main job done in {time.monotonic() - job.started:.1f} s; summary: {job.results / 'summary.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
