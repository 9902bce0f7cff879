"""Demo simulators (seed 000 robot arm, seed 001 UAV) and the demo bags they produce.

Oracles: the seed's printed grey-box start model (sysGRini), finite differences,
python-control's ZOH discretisation and DC gain, scipy's solve_ivp, the project's own
channel reader / bag reader, and regeneration (byte-identical bags).
"""
from __future__ import annotations

import filecmp
from pathlib import Path

import control
import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from scipy.integrate import solve_ivp

from kf_estimator.data.bag_reader import read_bag
from kf_estimator.data.channels import parse_channel, read_channel
from kf_estimator.demo import make_bags
from kf_estimator.demo import robot_arm_sim as arm
from kf_estimator.demo import uav_sim as uav
from kf_estimator.demo.bag_writer import TYPESTORE, write_bag

REPO = Path(__file__).resolve().parents[1]
SEED001_MODEL = REPO / "config/models/seed001_uav_lateral.yaml"


# -- robot arm -------------------------------------------------------------------------------
def test_arm_linearisation_matches_seed_sysGRini() -> None:
    """Seed 000's printed initial grey-box model (viscous friction only) from the same parameters."""
    m = arm.linear_model(arm.ArmParameters().without_friction_nonlinearity())
    printed = np.array([
        [0, 0, 1, -1, 0],
        [0, 0, 0, 1, -1],
        [-3493, 0, -12.26, 10.59, 0],
        [1022, -1004, 3.098, -3.588, 0.4902],
        [0, 2943, 0, 1.437, -1.437],
    ])
    np.testing.assert_allclose(m.A, printed, rtol=4e-4, atol=0)
    np.testing.assert_allclose(m.B[:, 0], [0, 0, 169.6, 0, 0], rtol=4e-4)
    np.testing.assert_array_equal(m.C, [[0, 0, 1, 0, 0]])


def test_arm_linearisation_at_rest_includes_coulomb_slope() -> None:
    """At rest the friction slope is Fv + (Fc + Fcs) beta: k33 = b (dg + Fv + (Fc + Fcs) beta)."""
    p = arm.ArmParameters()
    k33 = -arm.linear_model(p, speed=0.0).A[2, 2]
    assert k33 == pytest.approx((p.dg + p.Fv + (p.Fc + p.Fcs) * p.beta) / p.Jm, rel=1e-12)
    assert k33 > 600  # the stiction-like slope dominates at rest (vs 12.26 viscous)
    # at speed the Coulomb terms saturate and the seed's viscous-only k33 is recovered
    assert -arm.linear_model(p, speed=30.0).A[2, 2] == pytest.approx(12.26, rel=1e-3)


@pytest.mark.parametrize("speed,torsion", [(0.0, 0.0), (0.3, 0.05), (-2.0, -0.2), (12.0, 0.4)])
def test_arm_linearisation_matches_finite_differences(speed: float, torsion: float) -> None:
    p = arm.ArmParameters(kg3=3.0)  # exercise the cubic spring too
    m = arm.linear_model(p, speed=speed, torsion=torsion)
    x = np.array([torsion, 0.01, speed, speed - 0.1, speed + 0.2, 0.0])
    h = 1e-6
    J = np.empty((5, 5))
    for j in range(5):
        d = np.zeros(6)
        d[j] = h
        J[:, j] = (arm.derivative(x + d, 1.0, p) - arm.derivative(x - d, 1.0, p))[:5] / (2 * h)
    # evaluated at x3 = speed, x1 = torsion, the Jacobian does not depend on x2, x4, x5
    np.testing.assert_allclose(J, m.A, rtol=1e-6, atol=1e-4)


def test_arm_record_is_exactly_zoh_consistent_for_the_linear_arm() -> None:
    """With a linear arm the recorded samples obey x[k+1] = Ad x[k] + Bd u[k] (python-control ZOH)."""
    p = arm.ArmParameters().without_friction_nonlinearity()
    ref = arm.validation_reference(duration=2.0)
    sim = arm.simulate(ref, seed=3, params=p, noise=arm.ArmNoise(0.0, 0.0))
    m = arm.linear_model(p)
    d = control.c2d(control.ss(m.A, m.B, m.C, m.D), arm.TS, method="zoh")
    X, u = sim.x, sim.truth["u"]
    pred = X[:-1] @ d.A.T + u[:-1, None] @ d.B.T
    scale = np.max(np.abs(X), axis=0)
    assert np.max(np.abs(pred - X[1:]) / scale) < 1e-9
    np.testing.assert_array_equal(sim.y[:, 0], X[:, 2])  # y = x3 sampled at the controller instants
    np.testing.assert_array_equal(sim.u[:, 0], u)


def test_arm_rk4_matches_solve_ivp_on_the_nonlinear_arm() -> None:
    p = arm.ArmParameters()
    sim = arm.simulate(arm.estimation_reference(duration=1.0), seed=0, params=p)
    worst = 0.0
    for k in range(0, 199, 9):
        x0 = np.r_[sim.x[k], sim.truth["position"][k]]
        sol = solve_ivp(lambda _t, x: arm.derivative(x, sim.truth["u"][k], p), (0.0, arm.TS), x0,
                        method="DOP853", rtol=1e-11, atol=1e-12)
        worst = max(worst, float(np.max(np.abs(sol.y[:5, -1] - sim.x[k + 1]) / (1.0 + np.abs(sim.x[k + 1])))))
    # local error of ten 0.5 ms RK4 steps per period: ~1e-6, 1e5 times below the 0.1 rad/s speed noise
    assert worst < 1e-5


def test_arm_speed_loop_is_stable_with_plausible_bandwidth() -> None:
    p = arm.ArmParameters()
    ctrl = arm.SpeedController.design(p)
    m = arm.linear_model(p, speed=30.0)
    plant = control.c2d(control.ss(m.A, m.B, m.C, m.D), arm.TS, method="zoh")
    pi = control.tf([ctrl.kp, -ctrl.kp + ctrl.ki * arm.TS], [1, -1], arm.TS)
    loop = pi * plant
    _gm, pm, _wg, _wp = control.margin(loop)
    closed = control.feedback(loop, 1)
    assert np.max(np.abs(closed.poles())) < 1.0
    assert pm > 45.0
    w = np.logspace(-1, np.log10(600), 3000)
    mag = np.abs(closed(np.exp(1j * w * arm.TS)))
    bandwidth_hz = w[np.argmax(mag < 1 / np.sqrt(2))] / (2 * np.pi)
    assert 1.0 < bandwidth_hz < 9.0  # below the first flexible mode (9 Hz)


def test_arm_experiments_match_the_seed_description() -> None:
    est, val = arm.simulate_estimation(), arm.simulate_validation()
    assert est.data.N == val.data.N == 2000 and est.data.Ts == val.data.Ts == 0.005
    # references: peak 40 rad/s validation; estimation = multisine (16) + filtered square (20)
    assert np.max(np.abs(val.truth["reference"])) == pytest.approx(40.0)
    assert 30.0 < np.max(np.abs(est.truth["reference"])) < 36.0
    # the loop tracks the slow validation reference; the torque stays inside its limit
    assert np.std(val.truth["reference"] - val.truth["y"][:, 0]) < 2.0
    assert not est.truth["saturated"].any() and not val.truth["saturated"].any()
    # sensor noise is what ArmNoise says
    assert np.std(est.y[:, 0] - est.truth["y"][:, 0]) == pytest.approx(0.1, rel=0.1)
    assert np.std(est.u[:, 0] - est.truth["u"]) == pytest.approx(0.01, rel=0.1)
    # the motor angle is the integral of the motor speed
    qm = est.truth["position"]
    w = est.truth["y"][:, 0]
    assert np.max(np.abs(np.diff(qm) - 0.5 * arm.TS * (w[1:] + w[:-1]))) < 2e-3


def test_schroeder_multisine_has_a_flat_spectrum_on_its_lines() -> None:
    t = 0.005 * np.arange(2000)  # 10 s = one period of the 0.1 Hz grid
    freqs = np.arange(10, 401) * 0.1
    r = arm.schroeder_multisine(t, freqs, 16.0)
    assert np.max(np.abs(r)) == pytest.approx(16.0)
    spec = np.abs(np.fft.rfft(r))
    lines = spec[10:401]
    assert np.ptp(lines) / np.mean(lines) < 1e-9
    assert np.max(np.delete(spec, np.arange(10, 401))) < 1e-9 * np.mean(lines)


# -- UAV -------------------------------------------------------------------------------------
def test_uav_printed_parameters_agree_with_the_seed_model_file() -> None:
    doc = yaml.safe_load(SEED001_MODEL.read_text())
    for p in doc["parameters"]:
        value, std = uav.SEED001_RHO[p["name"]]
        assert (value, std) == pytest.approx((p["value"], p["std"]), rel=1e-12)
    np.testing.assert_allclose(np.diag(uav.MEASUREMENT_COVARIANCE), np.diag(doc["R"]))


def test_uav_truth_is_physically_consistent() -> None:
    m = uav.truth_model()
    sys = control.ss(m.A, m.B, m.C, m.D, m.Ts)
    dc = control.dcgain(sys)
    assert dc[0] == pytest.approx(1.0, abs=1e-8)  # unit position DC gain
    assert abs(dc[1]) < 1e-8  # no steady acceleration
    assert uav.position_dc_gain(m) == pytest.approx(1.0, abs=1e-8)
    rho, printed = uav.consistent_rho(), uav.SEED001_RHO
    assert abs(rho["rho4"] - printed["rho4"][0]) < 0.01 * printed["rho4"][1]
    # the transfer functions of the realisation are the documented ones
    z = np.exp(1j * 2 * np.pi * np.array([0.01, 0.1, 1.0, 10.0]) * m.Ts)
    den = z ** 4 + rho["rho1"] * z ** 3 + rho["rho2"] * z ** 2 + rho["rho3"] * z + rho["rho4"]
    resp = np.array([sys(zi) for zi in z])[:, :, 0]
    np.testing.assert_allclose(resp[:, 0], rho["rho5"] / den, rtol=1e-9)
    np.testing.assert_allclose(resp[:, 1], rho["rho5"] * (z - 1) ** 2 / m.Ts ** 2 / den, rtol=1e-9)
    # the printed acceleration numerator is the same polynomial scaled by about -1.05
    ratio = np.array([printed[k][0] / rho[k] for k in ("rho6", "rho7", "rho8")])
    assert np.all((ratio < -1.03) & (ratio > -1.06))


def test_uav_acceleration_is_the_second_difference_of_position() -> None:
    sim = uav.simulate_prbs(1)
    p, a = sim.truth["y"][:, 0], sim.truth["y"][:, 1]
    d2 = (p[2:] - 2 * p[1:-1] + p[:-2]) / uav.TS ** 2
    assert np.max(np.abs(d2 - a[:-2])) < 1e-9 * np.max(np.abs(a))
    assert 0.5 < np.max(np.abs(a)) < 5.0  # a few m/s^2 at most for +-0.5 m steps


def test_uav_experiments() -> None:
    sims = [uav.simulate_prbs(i) for i in (1, 2, 3)]
    for sim in sims:
        sp = sim.u[:, 0]
        assert sim.data.N == 13900 and sim.data.Ts == 0.01
        assert np.all(sp[:800] == 0.0) and np.all(sp[-400:] == 0.0)  # quiet before, rest after
        assert set(np.unique(sp[800:-400])) == {-0.5, 0.5}
        noise = sim.y - sim.truth["y"]
        np.testing.assert_allclose(np.var(noise, axis=0), np.diag(uav.MEASUREMENT_COVARIANCE), rtol=0.05)
        # steady position follows the set point (unit DC gain) at the end of the record
        assert abs(sim.truth["y"][-1, 0]) < 0.05
    assert not np.array_equal(sims[0].u, sims[1].u) and not np.array_equal(sims[1].u, sims[2].u)


def test_uav_imu_world_rotation_recovers_the_lateral_acceleration() -> None:
    sim = uav.simulate(uav.prbs_setpoint(3)[:3000], seed=103)  # first 30 s of experiment 3
    chan = parse_channel("/uav/imu:linear_acceleration.y@world")
    topics = {t.name: t for t in make_bags.uav_topics(sim)}
    msgs = [m for _s, m in topics["/uav/imu"].messages]
    got = np.array([read_channel(m, chan) for m in msgs])
    np.testing.assert_allclose(got, sim.y[:, 1], atol=1e-12)
    vertical = np.array([read_channel(m, parse_channel("/uav/imu:linear_acceleration.z@world")) for m in msgs[::97]])
    np.testing.assert_allclose(vertical, -uav.GRAVITY, atol=1e-12)  # specific force of a hover
    # body frame: tilted thrust, roll = atan(a / g); the body y axis sees only the noise, cos(roll) v
    f_body = sim.truth["specific_force"]
    noise = sim.y[:, 1] - sim.truth["y"][:, 1]
    np.testing.assert_allclose(f_body[:, 1], np.cos(sim.truth["roll"]) * noise, atol=1e-12)
    np.testing.assert_allclose(np.tan(sim.truth["roll"]) * uav.GRAVITY, sim.truth["y"][:, 1], atol=1e-12)


# -- bags ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bags")
    assert make_bags.main(["--out", str(out)]) == 0
    return out


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def test_bags_regenerate_byte_identically(bags: Path, tmp_path: Path) -> None:
    make_bags.main(["--out", str(tmp_path), "robot_arm_validation", "uav_prbs2"])
    for name in ("robot_arm_validation", "uav_prbs2"):
        files = _files(bags / name)
        assert files == _files(tmp_path / name)
        match, mismatch, errors = filecmp.cmpfiles(bags / name, tmp_path / name, files, shallow=False)
        assert not mismatch and not errors, (name, mismatch, errors)


def _flatten(msg: object, floats: list, other: list) -> None:
    """A deserialised message's numbers (floats, float arrays) and everything else, in field order."""
    if isinstance(msg, np.ndarray):
        floats.extend(msg.ravel().tolist())
        other.append(msg.shape)
    elif isinstance(msg, float):
        floats.append(msg)
    elif hasattr(msg, "__dataclass_fields__"):
        for name in msg.__dataclass_fields__:
            _flatten(getattr(msg, name), floats, other)
    elif isinstance(msg, list):
        other.append(len(msg))
        for x in msg:
            _flatten(x, floats, other)
    else:
        other.append(msg)


def test_committed_bags_are_current(bags: Path) -> None:
    """The committed demo bags are what make_demo_bags writes now: byte-identical, or (made with
    other numpy / scipy releases, whose rotations and filters may differ in the last bits) the
    same messages at the same times with floats equal to 1e-12."""
    committed = REPO / "bags"
    if not all((committed / n / "metadata.yaml").is_file() for n in make_bags.BAGS):
        pytest.skip(f"no committed demo bags in {committed}")
    for name in make_bags.BAGS:
        files = _files(bags / name)
        assert files == _files(committed / name)
        _m, mismatch, errors = filecmp.cmpfiles(bags / name, committed / name, files, shallow=False)
        if not mismatch and not errors:
            continue
        with AnyReader([bags / name]) as new, AnyReader([committed / name]) as old:
            assert [(c.topic, c.msgtype) for c in new.connections] == [(c.topic, c.msgtype) for c in old.connections]
            got: dict[str, tuple[list, list]] = {"new": ([], []), "old": ([], [])}
            for key, reader in (("new", new), ("old", old)):
                floats, other = got[key]
                for c, t, raw in reader.messages():
                    other.append((c.topic, t))
                    _flatten(reader.deserialize(raw, c.msgtype), floats, other)
        stale = f"bags/{name} is stale: run make_demo_bags"
        assert got["new"][1] == got["old"][1], stale   # topics, times, integers, strings, lengths
        np.testing.assert_allclose(got["new"][0], got["old"][0], rtol=1e-12, atol=1e-12, err_msg=stale)


EXPECTED_TOPICS = {
    "robot_arm": {"/robot_arm/motor_torque": "geometry_msgs/msg/WrenchStamped",
                  "/robot_arm/joint_states": "sensor_msgs/msg/JointState"},
    "uav": {"/uav/setpoint": "geometry_msgs/msg/PointStamped", "/uav/position": "geometry_msgs/msg/PointStamped",
            "/uav/imu": "sensor_msgs/msg/Imu"},
}


@pytest.mark.parametrize("name", list(make_bags.BAGS))
def test_bag_topics_types_counts_and_stamps(bags: Path, name: str) -> None:
    folder = bags / name
    assert make_bags.folder_size(folder) < 5_000_000
    meta = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 8 and meta["storage_identifier"] == "sqlite3"
    family = "robot_arm" if name.startswith("robot_arm") else "uav"
    n, step = (2000, 5_000_000) if family == "robot_arm" else (13900, 10_000_000)
    for entry in meta["topics_with_message_count"]:
        qos = yaml.safe_load(entry["topic_metadata"]["offered_qos_profiles"])
        assert qos[0]["reliability"] == 1 and qos[0]["durability"] == 2 and qos[0]["depth"] == 10
    with AnyReader([folder]) as reader:
        topics = {k: (v.msgtype, v.msgcount) for k, v in reader.topics.items()}
        assert topics == {t: (ty, n) for t, ty in EXPECTED_TOPICS[family].items()}
        stamps: dict[str, list[int]] = {t: [] for t in topics}
        for conn, t_bag, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert stamp == t_bag
            assert msg.header.frame_id
            stamps[conn.topic].append(stamp)
    for series in stamps.values():
        np.testing.assert_array_equal(series, make_bags.EPOCH_NS + step * np.arange(n))


def test_bags_round_trip_through_the_project_reader(bags: Path) -> None:
    arm_sim = arm.simulate_estimation(seed=0)
    data = read_bag(bags / "robot_arm_estimation", ["/robot_arm/motor_torque:wrench.torque.z"],
                    ["/robot_arm/joint_states:velocity[0]", "/robot_arm/joint_states:position[0]"])
    assert data.N == 2000 and data.Ts == pytest.approx(0.005)
    # inputs are held (exact); outputs are interpolated at float grid times (rounding ~1e-12)
    np.testing.assert_array_equal(data.u[:, 0], arm_sim.u[:, 0])
    np.testing.assert_allclose(data.y[:, 0], arm_sim.y[:, 0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(data.y[:, 1], arm_sim.truth["position"], rtol=1e-9, atol=1e-9)
    uav_sim = uav.simulate_prbs(1)
    data = read_bag(bags / "uav_prbs1", ["/uav/setpoint:point.y"],
                    ["/uav/position:point.y", "/uav/imu:linear_acceleration.y@world"])
    assert data.N == 13900 and data.Ts == pytest.approx(0.01)
    np.testing.assert_array_equal(data.u[:, 0], uav_sim.u[:, 0])
    np.testing.assert_allclose(data.y, uav_sim.y, rtol=1e-9, atol=1e-9)


def test_humble_and_jazzy_definitions_agree_for_the_demo_types() -> None:
    """The bags are written with the Humble typestore; Jazzy sees the same definitions and hashes."""
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    for types in EXPECTED_TOPICS.values():
        for msgtype in types.values():
            assert TYPESTORE.hash_rihs01(msgtype) == jazzy.hash_rihs01(msgtype)
            assert TYPESTORE.generate_msgdef(msgtype) == jazzy.generate_msgdef(msgtype)


def test_write_bag_refuses_to_replace_a_non_bag(tmp_path: Path) -> None:
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a rosbag2 folder"):
        write_bag(tmp_path / "precious", [], overwrite=True)
    with pytest.raises(FileExistsError, match="already exists"):
        write_bag(tmp_path / "precious", [])
    assert (tmp_path / "precious" / "notes.txt").read_text() == "keep me"


def test_make_demo_bags_rejects_unknown_names(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        make_bags.main(["--out", str(tmp_path), "no_such_bag"])
    assert "robot_arm_estimation" in capsys.readouterr().err
