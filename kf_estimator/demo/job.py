"""The main job's state (:class:`Job`), its constants and its failure (:class:`StepFailed`)."""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import KfEstimatorError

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


class StepFailed(KfEstimatorError):
    """A step of the job failed; ``step`` names it, the message says why (with the tail of the
    failed process's log, where the traceback of a crashed process is)."""

    def __init__(self, step: str, message: str) -> None:
        super().__init__(message)
        self.step = step


@dataclass
class Job:
    """Paths, options and everything the steps hand on to each other."""

    results: Path
    quick: bool
    python: str = sys.executable
    bags: dict[str, Path] = field(default_factory=dict)
    models: dict[str, Path] = field(default_factory=dict)
    identification: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: (filter key, correction_every) -> the :class:`~kf_estimator.demo.replay_step.Replay` made
    replays: dict[tuple[str, int], Any] = field(default_factory=dict)
    table: list[dict[str, Any]] = field(default_factory=list)
    uav: Any = None
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    plots: dict[str, Path] = field(default_factory=dict)
    started: float = field(default_factory=time.monotonic)
    #: prefix of this run's ROS node names and topic namespaces: other ROS users on the machine
    #: may share a domain id (e.g. a test replaying the same bag on the same topics)
    tag: str = field(default_factory=lambda: f"kfdemo{os.getpid()}")

    @property
    def logs(self) -> Path:
        return self.results / "logs"

    def say(self, text: str) -> None:
        """One progress line on stderr with the elapsed time."""
        print(f"[{PROG} {time.monotonic() - self.started:6.1f} s] {text}", file=sys.stderr, flush=True)

