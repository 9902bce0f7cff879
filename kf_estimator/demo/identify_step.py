"""Steps 1 and 2 of the main job: the demo bags, and one ``identify`` process per model."""
from __future__ import annotations

import json
import os
import subprocess
import time
from dataclasses import dataclass
from typing import Any

from ..share import share_path
from .job import (
    ARMAX_ORDERS,
    BAG_NAMES,
    MONTE_CARLO,
    PROG,
    QUICK_MONTE_CARLO,
    QUICK_SECONDS,
    REPO,
    SPEED,
    TORQUE,
    UAV_INPUT,
    UAV_OUTPUTS,
    Job,
    StepFailed,
)
from .processes import run_process, tail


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
    # longest first, so that the parallel slots end together: the PEM of the continuous ss model on
    # full runs, the grey box on quick ones, then the UAV grey box with its Monte-Carlo models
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
                failures.append(f"{ident.name} exited with status {code} (log {log}):\n{tail(log)}")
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

