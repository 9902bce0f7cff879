"""Longer robot-arm bags and a mobile robot's Twist + Odometry bag for the node benchmarks
(written into bench/out, never into bags/).

The 10 s seed-000 validation experiment (``robot_arm_sim.simulate_validation(seed=1)``, the
simulation behind ``bags/robot_arm_validation``) repeated end to end — its 0.1/0.3/0.5 Hz
reference has a 10 s period, so the joins are smooth — with stamps continuing on the 5 ms
grid, written by the demo's own topic builder and bag writer. The mobile robot's bag is the
tests' first-order velocity plant (``test/_robot_bags.py``): /cmd_vel geometry_msgs/Twist (no
header) and /odom nav_msgs/Odometry at 50 Hz.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from kf_estimator.data.dataset import IOData
from kf_estimator.demo import robot_arm_sim
from kf_estimator.demo.bag_trim import trim_bag
from kf_estimator.demo.bag_writer import write_bag
from kf_estimator.demo.make_bags import robot_arm_topics
from kf_estimator.demo.simulation import Simulation


def long_arm_bag(path: Path, seconds: float) -> Path:
    """A robot-arm bag of ``seconds`` of data at ``path`` (kept when it already exists)."""
    if (path / "metadata.yaml").is_file():
        return path
    sim = robot_arm_sim.simulate_validation(seed=1)
    reps = int(np.ceil(seconds / (sim.data.N * sim.data.Ts)))
    n = int(round(seconds / sim.data.Ts))
    data = IOData(u=np.tile(sim.u, (reps, 1))[:n], y=np.tile(sim.y, (reps, 1))[:n], Ts=sim.data.Ts,
                  name=f"robot_arm_{seconds:g}s")
    tiled = Simulation(data=data, x=np.tile(sim.x, (reps, 1))[:n],
                       truth={"position": np.tile(sim.truth["position"], reps)[:n]})
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bag(path, robot_arm_topics(tiled))


def segment_bag(src: Path, path: Path, seconds: float) -> Path:
    """The first ``seconds`` of the bag ``src`` (raw messages copied with rosbags) at ``path``;
    kept when it already exists."""
    if not (path / "metadata.yaml").is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        trim_bag(src, path, seconds)
    return path


def robot_bag(path: Path, seconds: float) -> tuple[Path, Path]:
    """(bag, model file): the mobile robot's /cmd_vel + /odom rosbag2 folder of ``seconds`` of data at
    ``path`` and the first-order model ``identify`` finds on it (both kept when they exist)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
    from _robot_bags import TS, simulate, write_rosbag2

    from kf_estimator.identification.cli import main as identify

    model = path.with_suffix(".yaml")
    if not (path / "metadata.yaml").is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_rosbag2(path, simulate(K=int(round(seconds / TS))), topics=("/cmd_vel", "/odom"))
    if not model.is_file() and identify(["--data", str(path), "--input", "/cmd_vel:linear.x", "--output",
                                         "/odom:twist.twist.linear.x", "--method", "ss", "--order", "1",
                                         "--out", str(model), "--quiet"]) != 0:
        raise RuntimeError(f"identify failed on {path}")
    return path, model
