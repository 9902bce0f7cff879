"""``make_demo_bags``: regenerate every demo bag (seeded, byte-identical on every run).

Bags (folder names under ``--out``, default ``<source tree>/bags`` or ``./bags``)::

    robot_arm_estimation  robot_arm_validation      seed 000, Ts = 5 ms, 10 s
        /robot_arm/motor_torque   geometry_msgs/WrenchStamped  wrench.torque.z  (N m)
        /robot_arm/joint_states   sensor_msgs/JointState "motor": position[0] qm (rad), velocity[0] (rad/s)
    uav_prbs1  uav_prbs2 (estimation)  uav_prbs3 (validation)   seed 001, Ts = 10 ms, 139 s
        /uav/setpoint   geometry_msgs/PointStamped  NED (frame "ned"), point.y lateral set point (m)
        /uav/position   geometry_msgs/PointStamped  NED, point.y lateral position (m)
        /uav/imu        sensor_msgs/Imu  body FRD specific force + orientation body -> NED;
                        channel /uav/imu:linear_acceleration.y@world is the lateral acceleration

Header stamps (and bag timestamps) start at :data:`EPOCH_NS` and step by exactly Ts.
The UAV bags are zstd file-compressed to stay under 5 MB.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import robot_arm_sim, uav_sim
from .bag_writer import Topic, imu, joint_state, point_stamped, wrench_stamped, write_bag
from .simulation import Simulation

#: first header stamp of every bag: 2023-11-14T22:13:20Z (ns since the Unix epoch)
EPOCH_NS = 1_700_000_000 * 1_000_000_000
#: constant NED altitude coordinate of the hovering UAV (m; z down, so 2 m above ground)
UAV_Z = -2.0


def _stamps(sim: Simulation) -> np.ndarray:
    step = int(round(sim.data.Ts * 1e9))
    return EPOCH_NS + step * np.arange(sim.data.N, dtype=np.int64)


def robot_arm_topics(sim: Simulation) -> list[Topic]:
    """The two robot-arm topics of ``sim`` (torque and joint state, one message each per sample)."""
    stamps = _stamps(sim)
    torque = sim.u[:, 0]
    speed = sim.y[:, 0]
    angle = sim.truth["position"]
    return [
        Topic("/robot_arm/motor_torque", "geometry_msgs/msg/WrenchStamped",
              [(int(s), wrench_stamped(int(s), "motor", (0.0, 0.0, 0.0), (0.0, 0.0, tq)))
               for s, tq in zip(stamps, torque)]),
        Topic("/robot_arm/joint_states", "sensor_msgs/msg/JointState",
              [(int(s), joint_state(int(s), "motor", ["motor"], [q], [w]))
               for s, q, w in zip(stamps, angle, speed)]),
    ]


def uav_topics(sim: Simulation) -> list[Topic]:
    """The three UAV topics of ``sim`` (set point, position, IMU)."""
    stamps = _stamps(sim)
    acc_var = float(uav_sim.MEASUREMENT_COVARIANCE[1, 1])
    acc_cov = (acc_var, 0.0, 0.0, 0.0, acc_var, 0.0, 0.0, 0.0, acc_var)
    t = sim.truth
    return [
        Topic("/uav/setpoint", "geometry_msgs/msg/PointStamped",
              [(int(s), point_stamped(int(s), "ned", (0.0, sp, UAV_Z))) for s, sp in zip(stamps, sim.u[:, 0])]),
        Topic("/uav/position", "geometry_msgs/msg/PointStamped",
              [(int(s), point_stamped(int(s), "ned", (0.0, p, UAV_Z))) for s, p in zip(stamps, sim.y[:, 0])]),
        Topic("/uav/imu", "sensor_msgs/msg/Imu",
              [(int(s), imu(int(s), "base_link_frd", q, w, f, linear_acceleration_covariance=acc_cov))
               for s, q, w, f in zip(stamps, t["quaternion"], t["angular_velocity"], t["specific_force"])]),
    ]


@dataclass(frozen=True)
class BagRecipe:
    """How one demo bag is made: simulator, topic builder, compression, description."""

    simulate: Callable[[], Simulation]
    topics: Callable[[Simulation], list[Topic]]
    compress: bool
    description: str


BAGS: dict[str, BagRecipe] = {
    "robot_arm_estimation": BagRecipe(
        lambda: robot_arm_sim.simulate_estimation(seed=0), robot_arm_topics, False,
        "seed 000 robot arm, estimation: 1-40 Hz multisine (16 rad/s) on a 1 Hz-filtered square wave (20 rad/s)"),
    "robot_arm_validation": BagRecipe(
        lambda: robot_arm_sim.simulate_validation(seed=1), robot_arm_topics, False,
        "seed 000 robot arm, validation: 0.1/0.3/0.5 Hz multisine, peak 40 rad/s"),
    "uav_prbs1": BagRecipe(lambda: uav_sim.simulate_prbs(1), uav_topics, True,
                           "seed 001 UAV lateral, PRBS 1 (estimation)"),
    "uav_prbs2": BagRecipe(lambda: uav_sim.simulate_prbs(2), uav_topics, True,
                           "seed 001 UAV lateral, PRBS 2 (estimation)"),
    "uav_prbs3": BagRecipe(lambda: uav_sim.simulate_prbs(3), uav_topics, True,
                           "seed 001 UAV lateral, PRBS 3 (validation)"),
}


def default_out() -> Path:
    """``<source tree>/bags`` when running from a checkout (setup.py next to the package), else ./bags."""
    root = Path(__file__).resolve().parents[2]
    return root / "bags" if (root / "setup.py").is_file() else Path.cwd() / "bags"


def make_bag(name: str, out: Path) -> Path:
    """Simulate and write the demo bag ``name`` into ``out / name`` (replacing an older one)."""
    if name not in BAGS:
        raise KeyError(f"unknown demo bag '{name}' (known: {', '.join(BAGS)})")
    recipe = BAGS[name]
    sim = recipe.simulate()
    return write_bag(out / name, recipe.topics(sim), compress=recipe.compress, overwrite=True,
                     custom_data={"generator": "kf_estimator.demo.make_bags", "description": recipe.description,
                                  "seed": str(sim.data.meta.get("seed"))})


def folder_size(path: Path) -> int:
    """Total size (bytes) of the files in ``path``."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: ``make_demo_bags [--out DIR] [NAME ...]``."""
    parser = argparse.ArgumentParser(prog="make_demo_bags", description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", metavar="NAME", help=f"bags to make (default: all of {', '.join(BAGS)})")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default: bags/ of the source tree, else ./bags)")
    args = parser.parse_args(argv)
    unknown = [n for n in args.names if n not in BAGS]
    if unknown:
        parser.error(f"unknown bag(s) {', '.join(unknown)} (known: {', '.join(BAGS)})")
    out = args.out or default_out()
    out.mkdir(parents=True, exist_ok=True)
    for name in args.names or list(BAGS):
        path = make_bag(name, out)
        print(f"{path}: {folder_size(path) / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

