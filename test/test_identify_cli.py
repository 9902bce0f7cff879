"""The ``identify`` command end to end (DaISy robot arm, synthetic CSV and bag) and its bad-input errors."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scipy.signal import dlsim, lfilter

from kf_estimator.identification.cli import build_parser, main
from kf_estimator.model import load_model

DAISY = Path(__file__).resolve().parents[2] / "shared/data/daisy"
TS = get_typestore(Stores.LATEST)
T = TS.types


def run(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


# -- synthetic data --------------------------------------------------------------------------
A2 = np.array([[1.5, -0.7], [1.0, 0.0]])
B2 = np.array([[1.0], [0.0]])
C2 = np.array([[0.4, 0.25]])
K2 = np.array([[0.5], [0.2]])


def innovations_record(N: int, seed: int, noise: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """u (N,), y (N,) of x+ = A x + B u + K e, y = C x + e with a PRBS-like input."""
    rng = np.random.default_rng(seed)
    u = np.sign(rng.standard_normal(N))
    e = noise * rng.standard_normal(N)
    x = np.zeros(2)
    y = np.empty(N)
    for t in range(N):
        y[t] = float(C2[0] @ x) + e[t]
        x = A2 @ x + B2[:, 0] * u[t] + K2[:, 0] * e[t]
    return u, y


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> Path:
    names = list(columns)
    table = np.column_stack([columns[n] for n in names])
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="")
    return path


@pytest.fixture(scope="module")
def siso_csv(tmp_path_factory) -> Path:
    u, y = innovations_record(1200, seed=1)
    folder = tmp_path_factory.mktemp("csv")
    return write_csv(folder / "siso.csv", {"time": 0.1 * np.arange(len(u)), "u": u + 3.0, "y": y + 5.0})


def _stamp(ns: int):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id="")


def write_bag(folder: Path, plugin: StoragePlugin, N: int = 400, empty: bool = False) -> Path:
    """Torque (WrenchStamped) -> motor speed (JointState velocity[0]) of a first-order system, Ts 5 ms."""
    rng = np.random.default_rng(2)
    torque = np.repeat(np.sign(rng.standard_normal(N // 4)), 4)
    speed = lfilter([0.0, 0.2], [1.0, -0.9], torque) + 0.01 * rng.standard_normal(N)
    V3 = T["geometry_msgs/msg/Vector3"]
    with Writer(folder, version=9, storage_plugin=plugin) as w:
        cj = w.add_connection("/robot_arm/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
        cw = w.add_connection("/robot_arm/motor_torque", "geometry_msgs/msg/WrenchStamped", typestore=TS)
        if empty:
            w.add_connection("/robot_arm/idle", "geometry_msgs/msg/WrenchStamped", typestore=TS)
        for k in range(N):
            ns = 1_700_000_000 * 10**9 + 5_000_000 * k
            js = T["sensor_msgs/msg/JointState"](header=_stamp(ns), name=["motor"], position=np.zeros(1),
                                                  velocity=np.array([speed[k]]), effort=np.zeros(1))
            wr = T["geometry_msgs/msg/WrenchStamped"](header=_stamp(ns), wrench=T["geometry_msgs/msg/Wrench"](
                force=V3(x=0.0, y=0.0, z=0.0), torque=V3(x=0.0, y=0.0, z=float(torque[k]))))
            w.write(cw, ns, TS.serialize_cdr(wr, wr.__msgtype__))
            w.write(cj, ns + 1000, TS.serialize_cdr(js, js.__msgtype__))
    return folder


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    return {"sqlite3": write_bag(root / "arm_sqlite3", StoragePlugin.SQLITE3, empty=True),
            "mcap": write_bag(root / "arm_mcap", StoragePlugin.MCAP)}


ARM_IN = "/robot_arm/motor_torque:wrench.torque.z"
ARM_OUT = "/robot_arm/joint_states:velocity[0]"


# -- help ------------------------------------------------------------------------------------
def test_help_documents_every_option(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    for action in build_parser()._actions:
        for flag in action.option_strings:
            assert flag in text
        if action.option_strings and action.dest != "help":
            assert action.help and len(action.help) > 15
    assert "examples:" in text and "--order 1:10" in text and "@world" in text


def test_module_entry_point_runs():
    out = subprocess.run([sys.executable, "-m", "kf_estimator.identification.cli", "--help"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--monte-carlo" in out.stdout


# -- end to end ------------------------------------------------------------------------------
@pytest.mark.skipif(not (DAISY / "robot_arm.csv").is_file(), reason=f"DaISy data not found at {DAISY}")
def test_daisy_robot_arm_ss_order_selection(tmp_path, capsys):
    report, model_path = tmp_path / "report", tmp_path / "robot_arm.yaml"
    code, out, err = run(["--data", DAISY / "robot_arm.csv", "--input", "torque", "--output", "acceleration",
                          "--ts", "1", "--split", "0.5", "--method", "ss", "--order", "1:10",
                          "--report", report, "--out", model_path, "--quiet"], capsys)
    assert code == 0, err
    assert err == ""  # --quiet
    summary = json.loads((report / "summary.json").read_text())
    assert [r["order"] for r in summary["orders_tried"]] == list(range(1, 11))
    for row in summary["orders_tried"]:
        assert np.isfinite(row["aic"]) and row["fpe"] > 0 and row["loss"] > 0
    assert summary["data"]["N_estimation"] == 512 and summary["data"]["N_validation"] == 512
    val = summary["fit"]["validation"]
    assert val["simulation"][0] >= 97.0, \
        f"validation simulation fit {val['simulation'][0]:.2f} % (order {summary['order']})"
    assert "acceleration" in out and f"{val['simulation'][0]:.2f}" in out
    model = load_model(model_path)
    assert model.inputs[0].name == "torque" and model.outputs[0].name == "acceleration"
    prov = model.provenance
    assert prov["method"] == "ssest" and prov["tool_version"] and prov["created"].endswith("+00:00")
    assert prov["fit_percent"]["validation"]["simulation"][0] == pytest.approx(val["simulation"][0])
    # default --initial-state auto: the record is a steady periodic run, so x0 is estimated
    assert summary["stable"] and prov["initial_state"] == "estimate" and prov["initial_state_option"] == "auto"
    # default --feedthrough auto: the acceleration responds to the torque within the sample (D by AIC)
    assert prov["feedthrough"] is True and "feedthrough (auto): estimated" in prov["feedthrough_rule"]
    assert np.any(model.D != 0)
    assert not prov["pem"]["stopped_at_budget"]
    for png in ("compare_estimation", "compare_validation", "residuals_validation", "coherence",
                "order_selection", "bode", "pole_zero"):
        assert (report / f"{png}.png").stat().st_size > 5000


def test_synthetic_csv_recovers_poles_and_offsets(siso_csv, tmp_path, capsys):
    report, model_path = tmp_path / "r", tmp_path / "m.yaml"
    code, out, err = run(["--data", siso_csv, "--time-column", "time", "--input", "u", "--output", "y",
                          "--split", "0.7", "--detrend", "--order", "1:4", "--k-step", "5",
                          "--report", report, "--out", model_path], capsys)
    assert code == 0, err
    assert "[identify" in err and "chosen order" in err  # progress on stderr
    summary = json.loads((report / "summary.json").read_text())
    assert summary["order"] == 2 and summary["k_step"] == 5 and summary["Ts"] == pytest.approx(0.1)
    model = load_model(model_path)
    # the plant's poles: its first `order` states (a simulation-kind model appends its noise model's)
    n = summary["order"]
    assert model.n == n + model.provenance["noise_model_order"]
    poles = np.sort_complex(np.linalg.eigvals(model.A[:n, :n]))
    truth = np.sort_complex(np.linalg.eigvals(A2))
    np.testing.assert_allclose(poles, truth, atol=0.02)
    assert np.allclose(np.sort_complex(np.array([complex(*p) for p in summary["poles"]])),
                       np.sort_complex(np.linalg.eigvals(model.A)))
    fit = summary["fit"]["validation"]
    assert fit["prediction_1"][0] > fit["prediction_5"][0] > fit["simulation"][0] > 90.0
    assert summary["stable"] is True
    assert summary["residuals"]["validation"]["auto_outside"][0] <= 2, summary["residuals"]
    assert model.extra["input_offset"][0] == pytest.approx(3.0, abs=0.1)
    assert model.extra["output_offset"][0] == pytest.approx(5.0 + 0.0, abs=0.5)
    assert model.provenance["detrend"] is True and model.provenance["fpe"] == pytest.approx(summary["fpe"])
    table = out.splitlines()
    assert any(line.startswith("y ") and f"{fit['simulation'][0]:.2f}" in line for line in table)


def test_focus_simulation_option(siso_csv, tmp_path, capsys):
    """--focus simulation: output-error PEM (K = 0) then the noise model K; poles still recovered."""
    model_path = tmp_path / "m.yaml"
    code, out, err = run(["--data", siso_csv, "--time-column", "time", "--input", "u", "--output", "y",
                          "--split", "0.7", "--detrend", "--order", "2", "--focus", "simulation",
                          "--out", model_path, "--quiet"], capsys)
    assert code == 0, err
    model = load_model(model_path)
    assert model.provenance["fit_focus"] == "simulation"
    assert model.provenance["method_detail"] == "ssest (CVA subspace + PEM (simulation focus))"
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(model.A)), np.sort_complex(np.linalg.eigvals(A2)),
                               atol=0.02)
    assert np.any(model.K != 0)


@pytest.mark.parametrize("flag,estimated", [(["--feedthrough"], True), (["--feedthrough", "off"], False)])
def test_feedthrough_option(siso_csv, tmp_path, capsys, flag, estimated):
    """A bare --feedthrough estimates D, --feedthrough off keeps it zero; both said in the provenance."""
    model_path = tmp_path / "m.yaml"
    code, out, err = run(["--data", siso_csv, "--time-column", "time", "--input", "u", "--output", "y",
                          "--split", "0.7", "--detrend", "--order", "2", *flag, "--out", model_path, "--quiet"],
                         capsys)
    assert code == 0, err
    prov = load_model(model_path).provenance
    assert prov["feedthrough"] is estimated and "(given)" in prov["feedthrough_rule"]
    assert bool(np.any(load_model(model_path).D != 0)) is estimated


def test_synthetic_csv_arx_orders(siso_csv, tmp_path, capsys):
    code, out, err = run(["--data", siso_csv, "--time-column", "time", "--input", "u", "--output", "y",
                          "--validation-data", siso_csv, "--detrend", "--method", "arx", "--orders", "2", "2", "1",
                          "--report", tmp_path, "--quiet"], capsys)
    assert code == 0, err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["order"] == [2, 2, 1] and summary["n_states"] == 2
    assert summary["fit"]["estimation"]["prediction_1"][0] > 90.0


@pytest.mark.parametrize("plugin", ["sqlite3", "mcap"])
def test_bag_end_to_end_units_and_names(bags, plugin, tmp_path, capsys):
    model_path = tmp_path / "arm.yaml"
    code, out, err = run(["--data", bags[plugin], "--split", "0.5", "--input", ARM_IN, "--output", ARM_OUT,
                          "--order", "1:3", "--out", model_path, "--quiet"], capsys)
    assert code == 0, err
    model = load_model(model_path)
    assert model.Ts == pytest.approx(0.005)
    assert (model.inputs[0].name, model.inputs[0].unit) == ("motor_torque_wrench_torque_z", "N m")
    assert (model.outputs[0].name, model.outputs[0].unit) == ("joint_states_velocity_0", "rad/s")
    assert model.provenance["channels"] == {"inputs": [ARM_IN], "outputs": [ARM_OUT]}
    assert np.abs(np.linalg.eigvals(model.A)).max() == pytest.approx(0.9, abs=0.02)
    assert "joint_states_velocity_0" in out


def test_grey_uncertainty_and_order_sweep(tmp_path, capsys):
    rng = np.random.default_rng(3)
    N, Ts = 800, 0.05
    A = np.array([[1.6, -0.8], [1.0, 0.0]])
    C = np.array([[0.5, 0.3], [0.1, -0.2]])
    u = np.sign(rng.standard_normal(N))
    _, y, _ = dlsim((A, np.array([[1.0], [0.0]]), C, np.zeros((2, 1)), Ts), u)
    y = y + 0.01 * rng.standard_normal(y.shape)
    csv = write_csv(tmp_path / "tf2.csv", {"u": u, "y1": y[:, 0], "y2": y[:, 1]})
    report = tmp_path / "rep"
    code, out, err = run(["--data", csv, "--ts", Ts, "--input", "u", "--output", "y1", "--output", "y2",
                          "--split", "0.6", "--method", "grey", "--structure", "shared_tf",
                          "--structure-option", "den_order=2", "--structure-option", "num_orders=[1,1]",
                          "--structure-option", f"Ts={Ts}", "--uncertainty", "--monte-carlo", "40",
                          "--order-sweep", "--sweep-den", "1:2", "--sweep-num", "0,0", "1,1", "2,2",
                          "--report", report, "--quiet"], capsys)
    assert code == 0, err
    summary = json.loads((report / "summary.json").read_text())
    unc = summary["uncertainty"]
    assert unc["n_models"] == 40 and unc["stable_fraction"] == 1.0
    truth = {"a1": -1.6, "a2": 0.8, "b1_0": 0.5, "b1_1": 0.3, "b2_0": 0.1, "b2_1": -0.2}
    for row in unc["parameters"]:
        assert abs(row["value"] - truth[row["name"]]) < 5 * row["std"] + 1e-3, row
    sweep = summary["order_sweep"]
    cells = {(r["den_order"], tuple(r["num_orders"])): r for r in sweep["rows"]}
    assert cells[(1, (2, 2))]["status"] == "n/a"
    assert min(cells[(2, (1, 1))]["fit_energy_percent"]) > 99.0
    assert max(cells[(1, (0, 0))]["fit_energy_percent"]) < cells[(2, (1, 1))]["fit_energy_percent"][0]
    assert summary["fit"]["validation"]["simulation"][0] > 99.0
    for png in ("bode", "pole_zero", "order_sweep"):
        assert (report / f"{png}.png").stat().st_size > 5000
    assert "order sweep" in out and "N/A" in out and "b2_1" in out


# -- bad input: one error line, exit code 2 ----------------------------------------------------
def _bad(argv: list, capsys, *needles: str) -> str:
    code, out, err = run(argv + ["--quiet"], capsys)
    assert code == 2, (out, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("identify: error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def test_bad_csv_missing_column(siso_csv, capsys):
    _bad(["--data", siso_csv, "--ts", "1", "--input", "force", "--output", "y"], capsys,
         "no column 'force'", "columns: time, u, y")


def test_bad_csv_mismatched_lengths(tmp_path, capsys):
    path = tmp_path / "ragged.csv"
    path.write_text("u,y\n1,2\n3,4\n5\n")
    _bad(["--data", path, "--ts", "1", "--input", "u", "--output", "y"], capsys,
         "line 4 has 1 fields, the header has 2")


def test_bad_validation_sample_time(siso_csv, tmp_path, capsys):
    other = write_csv(tmp_path / "v.csv", {"time": 0.2 * np.arange(50), "u": np.ones(50), "y": np.ones(50)})
    _bad(["--data", siso_csv, "--validation-data", other, "--time-column", "time", "--input", "u", "--output", "y"],
         capsys, "Ts = 0.2 s", "0.1 s")


def test_bad_nan_rows(tmp_path, capsys):
    path = tmp_path / "nan.csv"
    path.write_text("u,y\n" + "".join(f"{i % 3},{i}\n" for i in range(20)) + "1,\n2,nan\n")
    _bad(["--data", path, "--ts", "1", "--input", "u", "--output", "y"], capsys, "2 of 22 samples hold NaN",
         "rows 20, 21", "channels y")


def test_bad_not_persistently_exciting(tmp_path, capsys):
    n = 300
    path = write_csv(tmp_path / "flat.csv", {"u": np.full(n, 2.0), "y": np.random.default_rng(0).standard_normal(n)})
    _bad(["--data", path, "--ts", "1", "--input", "u", "--output", "y", "--order", "2"], capsys,
         "input 'u' is constant")
    _bad(["--data", path, "--ts", "1", "--input", "u", "--output", "y", "--method", "arx", "--orders", "2", "2", "1"],
         capsys, "input 'u' is constant")


def test_bad_order_too_high(siso_csv, tmp_path, capsys):
    short = write_csv(tmp_path / "short.csv", {"u": np.sign(np.sin(np.arange(80) * 1.3)), "y": np.arange(80.0)})
    _bad(["--data", short, "--ts", "1", "--input", "u", "--output", "y", "--order", "30"], capsys, "too high")
    _bad(["--data", short, "--ts", "1", "--input", "u", "--output", "y", "--method", "oe", "--orders", "30", "30", "1"],
         capsys, "too high")


def test_bad_bag_topic_and_field(bags, capsys):
    _bad(["--data", bags["mcap"], "--input", "/robot_arm/torque:data", "--output", ARM_OUT], capsys,
         "no topic '/robot_arm/torque'", "/robot_arm/motor_torque (geometry_msgs/msg/WrenchStamped")
    _bad(["--data", bags["sqlite3"], "--input", ARM_IN, "--output", "/robot_arm/joint_states:speed[0]"], capsys,
         "no field 'speed'", "velocity")
    _bad(["--data", bags["sqlite3"], "--input", ARM_IN, "--output", "/robot_arm/joint_states:velocity[3]"], capsys,
         "index [3] out of range (1 elements)")


def test_bad_bag_empty_topic(bags, capsys):
    _bad(["--data", bags["sqlite3"], "--input", "/robot_arm/idle:wrench.torque.z", "--output", ARM_OUT], capsys,
         "topic '/robot_arm/idle' has no messages")


@pytest.mark.parametrize("plugin", ["sqlite3", "mcap"])
def test_bad_truncated_bag(tmp_path, plugin, capsys):
    folder = write_bag(tmp_path / "cut", StoragePlugin.SQLITE3 if plugin == "sqlite3" else StoragePlugin.MCAP, N=100)
    inner = next(p for p in folder.iterdir() if p.suffix in (".db3", ".mcap"))
    inner.write_bytes(inner.read_bytes()[: inner.stat().st_size // 2])
    _bad(["--data", folder, "--input", ARM_IN, "--output", ARM_OUT], capsys, "cannot be opened", str(folder))


def test_bad_missing_metadata(tmp_path, capsys):
    folder = write_bag(tmp_path / "nometa", StoragePlugin.SQLITE3, N=40)
    (folder / "metadata.yaml").unlink()
    _bad(["--data", folder, "--input", ARM_IN, "--output", ARM_OUT], capsys, "missing metadata.yaml", "nometa.db3")


def test_bad_option_combinations(siso_csv, tmp_path, capsys):
    base = ["--data", siso_csv, "--time-column", "time", "--input", "u", "--output", "y"]
    _bad(base + ["--method", "arx"], capsys, "needs --orders na nb nk")
    _bad(base + ["--split", "0.5", "--validation-data", siso_csv], capsys, "either --validation-data or --split")
    _bad(base + ["--method", "grey"], capsys, "needs --structure")
    _bad(base + ["--method", "grey", "--structure", "no_such_structure"], capsys, "not a registered name")
    _bad(["--data", tmp_path / "nowhere.csv", "--ts", "1", "--input", "u", "--output", "y"], capsys,
         "no such file or folder")
    _bad(["--data", siso_csv, "--ts", "1", "--input", ARM_IN, "--output", "y"], capsys, "channels are column names")
