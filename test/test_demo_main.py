"""The main job (``demo``): a shortened run end to end, and the pieces of the seed-001 study.

The end-to-end test runs ``python -m kf_estimator.demo.main --quick`` as a user would (a few
seconds of each bag, fewer Monte-Carlo models) and checks what the full run shows (see the
README table): the KF's 1-step fit on the robot-arm validation data >= 95 %, every filter's
10-step fit below its 1-step fit, every node equal to the offline core on the same bag, and
the UAV position FIT >= 99 %.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from kf_estimator.demo import uav_kalman, uav_sim
from kf_estimator.estimators.multirate import run

REPO = Path(__file__).resolve().parents[1]
BAGS = REPO / "bags"


def _demo(*args: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kf_estimator.demo.main", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=timeout)


@pytest.fixture(scope="module")
def quick() -> Iterator[tuple[subprocess.CompletedProcess, dict, Path]]:
    if not (BAGS / "robot_arm_validation" / "metadata.yaml").is_file():
        pytest.skip("demo bags not in bags/ (regenerate with make_demo_bags)")
    # own temporary folder: pytest's numbered basetemp folders are pruned by concurrent sessions
    with tempfile.TemporaryDirectory(prefix="kf_estimator_demo_") as tmp:
        out = Path(tmp)
        proc = _demo("--quick", "--results", str(out), timeout=280)
        assert proc.returncode == 0, f"demo --quick failed:\n{proc.stderr[-4000:]}"
        yield proc, json.loads((out / "results.json").read_text()), out


@pytest.mark.timeout(300)
def test_quick_robot_arm_fits(quick: tuple) -> None:
    _proc, res, _out = quick
    rows = {r["key"]: r for r in res["seed000"]}
    assert {"kf", "ekf", "ukf", "pf", "armax"} <= {k for k, r in rows.items() if r["replayed"]}
    assert rows["kf"]["fit_1"] >= 95.0
    for key, r in rows.items():
        one, ten = (r["fit_1"], r["fit_10"]) if r["replayed"] else (r["core_1"], r["core_10"])
        assert ten < one, f"{key}: 10-step fit {ten:.2f} % not below the 1-step fit {one:.2f} %"
        if r["replayed"]:  # the node replayed through bag_player / bag_recorder = the offline core
            for every in (1, 10):
                assert r[f"fit_{every}"] == pytest.approx(r[f"core_{every}"], abs=1e-6), (key, every)
    for name, rep in res["replays"].items():
        assert " late=0 " in rep["node_summary"] and " rejected=0 " in rep["node_summary"], (name, rep)


@pytest.mark.timeout(300)
def test_quick_uav_study(quick: tuple) -> None:
    _proc, res, _out = quick
    s = res["seed001"]
    assert s["runs"]["likelihood/time-varying"]["position"] >= 99.0
    assert s["observability_rank"] == s["n"] == s["reachability_rank"] == 4
    assert s["q_sweep_pick"] in uav_kalman.Q_SWEEP
    assert uav_kalman.LOG10_Q_BOUNDS[0] < np.log10(s["q_auto"]) < uav_kalman.LOG10_Q_BOUNDS[1]
    V = np.array(s["V"])  # seed 001's V, measured on the quiet segment of the simulated bag
    assert V[0, 0] == pytest.approx(1.83e-7, rel=0.5) and V[1, 1] == pytest.approx(6.83e-3, rel=0.5)


@pytest.mark.timeout(300)
def test_quick_outputs(quick: tuple) -> None:
    proc, res, out = quick
    assert "Seed 000" in proc.stdout and "Seed 001" in proc.stdout
    assert (out / "summary.md").is_file()
    for name, path in res["plots"].items():
        assert Path(path).is_file() and Path(path).stat().st_size > 1000, name
    for ident in ("seed000_linsys1", "seed000_linsys2", "seed000_bj", "seed000_greybox", "seed001_uav_lateral"):
        assert Path(res["models"][ident]).is_file()


def test_failed_step_is_named_and_exit_nonzero(tmp_path: Path) -> None:
    proc = _demo("--skip-identification", "--skip-nodes", "--results", str(tmp_path), timeout=120)
    assert proc.returncode == 1
    assert "FAILED step 'models'" in proc.stderr and "seed000_armax" in proc.stderr


def test_summary_does_not_import_the_runner() -> None:
    """The printed report and summary.md stand without the job's command line (no import cycle)."""
    code = "import sys\nimport kf_estimator.demo.summary\nprint('kf_estimator.demo.main' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


def test_results_over_shipped_models_refused() -> None:
    proc = _demo("--results", str(REPO / "config" / "models"), timeout=60)
    assert proc.returncode == 2 and "shipped config" in proc.stderr


def test_averaged_run_is_the_average_of_the_runs() -> None:
    """The sweep's shortcut: the KF estimates are affine in x(1), so the run from the mean initial
    state equals the mean of the runs (checked against 3 separate runs)."""
    sim = uav_sim.simulate_prbs(3)
    data = sim.data.segment(0, 1500)
    model = uav_sim.truth_model()
    V = np.diag([1.83e-7, 6.83e-3])
    W = uav_kalman.process_covariance(model, 0.1)
    rand = np.random.default_rng(3).random((3, model.n))
    runs = [run(uav_kalman.kalman(model, W, V, uav_kalman.initial_state(model, data.y[0], W, r)), data.u, data.y)
            for r in rand]
    avg = uav_kalman.averaged_run(model, data, W, V, rand)
    mean = np.mean([r.y_corr for r in runs], axis=0)
    assert np.max(np.abs(avg.y_corr - mean)) <= 1e-9 * np.max(np.abs(mean))
    assert np.max(np.abs(runs[0].y_corr - runs[1].y_corr)) > 1e-6 * np.max(np.abs(mean))  # they do differ


def test_likelihood_recovers_the_simulated_process_noise() -> None:
    """Known truth: on the simulator's own model the automatic Q is the simulated set-point noise
    variance (process_std = 0.01 m -> Q = 1e-4 m^2) within a factor 3."""
    data = uav_kalman.read_uav(BAGS / "uav_prbs3") if (BAGS / "uav_prbs3").is_dir() else uav_sim.simulate_prbs(3).data
    model = uav_sim.truth_model()
    seg = uav_kalman.quiet_segment(data)
    V = uav_kalman.measurement_covariance(data, seg)
    q, _n = uav_kalman.auto_q(model, data, V, seg.stop)
    assert 1e-4 / 3 < q < 3e-4
