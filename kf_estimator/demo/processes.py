"""The job's processes: run one to completion, start one in the background, wait until idle."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from .job import REPO, Job, StepFailed


def tail(path: Path, lines: int = 15) -> str:
    """The last ``lines`` lines of the log at ``path``, indented (for a failure message)."""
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
            raise StepFailed(step, f"{name}: no result after {timeout:g} s (log {log}):\n{tail(log)}") from None
    if proc.returncode != 0:
        raise StepFailed(step, f"{name} exited with status {proc.returncode} (log {log}):\n{tail(log)}")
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

