"""ament_python package setup for kf_estimator.

The ROS 2 Python packages (rclpy, message packages) are deliberately *not* in
install_requires: a machine with a system ROS 2 uses its own rclpy, and
scripts/setup.sh installs the ROS 2 wheels only where no ROS 2 is present.
"""
import os

from setuptools import find_packages, setup

PACKAGE = "kf_estimator"

EXECUTABLES = {
    "identify": "kf_estimator.identification.cli:main",
    "kalman_node": "kf_estimator.nodes.kalman_node:main",
    "ekf_node": "kf_estimator.nodes.ekf_node:main",
    "ukf_node": "kf_estimator.nodes.ukf_node:main",
    "pf_node": "kf_estimator.nodes.pf_node:main",
    "armax_rls_node": "kf_estimator.nodes.armax_rls_node:main",
    "bag_player": "kf_estimator.tools.bag_player:main",
    "bag_recorder": "kf_estimator.tools.bag_recorder:main",
    "replay": "kf_estimator.tools.replay:main",
    "smoke": "kf_estimator.demo.smoke:main",
    "demo": "kf_estimator.demo.main:main",
    "make_demo_bags": "kf_estimator.demo.make_bags:main",
}


def _tree(folder: str) -> list[tuple[str, list[str]]]:
    """(install dir, files) pairs for every file below ``folder``."""
    out = []
    for root, _dirs, files in os.walk(folder):
        paths = [os.path.join(root, f) for f in files]
        if paths:
            out.append((os.path.join("share", PACKAGE, root), paths))
    return out


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench", "bench.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        *_tree("config"),
        *_tree("bags"),
    ],
    install_requires=[
        "numpy>=1.24",
        "scipy>=1.10",
        "control>=0.10",
        "rosbags>=0.10",
        "pyyaml>=6",
        "matplotlib>=3.7",
        "threadpoolctl>=3",
    ],
    zip_safe=True,
    maintainer="kf_estimator maintainers",
    maintainer_email="maintainers@kf-estimator.org",
    description="Identified models to online Kalman/EKF/UKF/PF/ARMAX estimator nodes for ROS 2.",
    license="BSD-3-Clause",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [f"{name} = {target}" for name, target in EXECUTABLES.items()],
    },
)
