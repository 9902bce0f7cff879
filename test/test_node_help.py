"""``<node> --help`` / ``-h``: every node prints its parameters (defaults, ranges, descriptions from
its ParamSpec table) and exits 0 without starting ROS; ``--help`` after ``--ros-args`` is ROS's."""
from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

NODES = ("kalman_node", "ekf_node", "ukf_node", "pf_node", "armax_rls_node")


@pytest.mark.parametrize("name", NODES)
def test_help_lists_every_parameter_and_ros_never_starts(name, capsys, monkeypatch):
    from kf_estimator.nodes import runner

    monkeypatch.setattr(runner.rclpy, "init", lambda *a, **k: pytest.fail("rclpy.init called"))
    module = importlib.import_module(f"kf_estimator.nodes.{name}")
    cls = next(v for v in vars(module).values() if isinstance(v, type) and getattr(v, "NODE_NAME", "") == name)
    for flag in ("--help", "-h"):
        assert module.main([name, flag]) == 0
        out = capsys.readouterr().out
        assert out.startswith(f"usage: {name} ")
        for spec in cls.parameter_specs():
            assert f"  {spec.name}  (default " in out, spec.name
            assert " ".join(spec.expected().split()) in " ".join(out.split()), spec.name
    assert "an integer in [1, 1000000]" in out and "changeable at run time" in out and "read-only" in out


def test_help_as_a_process_exits_0_quickly():
    proc = subprocess.run([sys.executable, "-m", "kf_estimator.nodes.pf_node", "--help"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0 and "particles  (default 1000; read-only)" in proc.stdout, proc.stderr
    assert "an integer in [2, 1000000]" in proc.stdout and proc.stderr == ""


def test_help_is_only_the_programs_own_flag():
    from kf_estimator.nodes.help import wants_help

    assert wants_help(["p", "-h"]) and wants_help(["p", "--help", "--ros-args"])
    assert not wants_help(["p", "--ros-args", "--help"]) and not wants_help(["-h"]) and not wants_help(["p"])
