"""Fuzzed files (hypothesis): model files, node params files, identify's CSVs and bags (issue 8).

Every bad file is refused with ONE line naming the key (or parameter, column, file), what was
expected and what was found - never a traceback. Model files: :func:`load_model` raises
:class:`ModelFileError`; a node started on one exits 2. Params files: the node's console main
returns 2 with one ``<node>: error: parameter '<name>': expected ..., found ...`` line.
``identify``: exit 2 with one ``identify: error: ...`` line.
"""
from __future__ import annotations

import copy
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import JOINTS, REPO, TORQUE, simulate_linsys2, write_arm_bag
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kf_estimator.model.model_file import ALLOWED, REQUIRED, ModelFileError, load_model

MODEL = REPO / "config/models/seed000_linsys2.yaml"
BASE = yaml.safe_load(MODEL.read_text())
MATRICES = ("A", "B", "C", "D", "K", "noise_variance")
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def one_line(text: str) -> None:
    assert "\n" not in text.strip() and "Traceback" not in text, text


# -- model files ---------------------------------------------------------------------------
def _mutations() -> st.SearchStrategy:
    """(description, key, mutate(doc) -> None, words the message must contain)."""
    missing = st.sampled_from(REQUIRED).map(lambda k: ("missing", k, lambda d, k=k: d.pop(k), ["missing"]))
    unknown = st.from_regex(r"[a-z][a-z_]{2,12}", fullmatch=True).filter(lambda k: k not in ALLOWED).map(
        lambda k: ("unknown", k, lambda d, k=k: d.__setitem__(k, 1), ["unknown"]))

    def drop_row(d, k):
        d[k] = d[k][:-1]

    def add_col(d, k):
        d[k] = [row + [0.0] for row in d[k]]

    shape = st.tuples(st.sampled_from(MATRICES), st.sampled_from([drop_row, add_col])).map(
        lambda t: ("shape", t[0], lambda d, t=t: t[1](d, t[0]), ["expected", "found"]))
    bad_values = st.sampled_from(["a string", True, {"a": 1}, 3.5])
    wrong_type = st.tuples(st.sampled_from(MATRICES + ("name", "inputs", "Ts", "domain", "format", "provenance")),
                           bad_values).filter(lambda t: not (t[0] in ("Ts",) and t[1] == 3.5)
                                              # a bare number is a valid 1 x 1 matrix (D, noise_variance)
                                              and not (t[0] in ("A", "D", "noise_variance") and t[1] == 3.5)
                                              and not (t[0] == "name" and t[1] == "a string")
                                              and not (t[0] == "provenance" and isinstance(t[1], dict))).map(
        lambda t: ("type", t[0], lambda d, t=t: d.__setitem__(t[0], t[1]), ["found"]))

    def poke(d, k, i, j, v):
        rows = d[k]
        rows[i % len(rows)][j % len(rows[0])] = v

    non_finite = st.tuples(st.sampled_from(MATRICES), st.integers(0, 6), st.integers(0, 6),
                           st.sampled_from([math.nan, math.inf, -math.inf])).map(
        lambda t: ("non-finite", t[0], lambda d, t=t: poke(d, *t), ["finite", "found"]))
    neg = st.floats(min_value=1e-6, max_value=1e6)
    non_psd = st.one_of(
        neg.map(lambda v: ("non-PSD", "noise_variance", lambda d, v=v: d.__setitem__("noise_variance", [[-v]]),
                           ["positive semi-definite", "found"])),
        neg.map(lambda v: ("non-PSD", "P0", lambda d, v=v: d.__setitem__(
            "P0", np.diag([1.0] * 6 + [-v]).tolist()), ["positive semi-definite", "found"])),
        neg.map(lambda v: ("asymmetric", "P0", lambda d, v=v: d.__setitem__(
            "P0", (np.eye(7) + np.triu(np.full((7, 7), v), 1)).tolist()), ["symmetric", "found"])),
    )
    return st.one_of(missing, unknown, shape, wrong_type, non_finite, non_psd)


@SETTINGS
@given(mutation=_mutations())
def test_bad_model_file_is_refused_naming_the_key(tmp_path_factory, mutation):
    what, key, mutate, words = mutation
    doc = copy.deepcopy(BASE)
    mutate(doc)
    path = tmp_path_factory.mktemp("m") / "model.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ModelFileError) as info:
        load_model(path)
    text = str(info.value)
    one_line(text)
    assert str(path) in text
    assert key in text, (what, text)
    for w in words:
        assert w in text, (what, text)


def test_node_started_on_a_bad_model_file_exits_2_with_one_line(tmp_path):
    """As a process (what a user runs): a non-PSD noise variance in the model file."""
    doc = copy.deepcopy(BASE)
    doc["noise_variance"] = [[-0.5]]
    model = tmp_path / "bad_model.yaml"
    model.write_text(yaml.safe_dump(doc))
    params = tmp_path / "params.yaml"
    params.write_text(f"/**:\n  ros__parameters:\n    model_file: {model}\n")
    proc = subprocess.run([sys.executable, "-m", "kf_estimator.nodes.kalman_node", "--ros-args", "--params-file",
                           str(params)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("kalman_node: error: model file ") and "key 'noise_variance'" in lines[0]
    assert "positive semi-definite" in lines[0] and "-0.5" in lines[0]



def _bomb(levels: int, width: int, mapping: bool) -> str:
    """A flow-style alias bomb: ``levels`` anchors each referring ``width`` times to the previous one."""
    first = "[" + ", ".join(['"lol"'] * width) + "]"
    refs = [(", ".join(f"k{j}: *a{i}" for j in range(width)) if mapping else ", ".join([f"*a{i}"] * width))
            for i in range(levels)]
    body = [f"&a0 {first}"] + [("&a%d {%s}" if mapping else "&a%d [%s]") % (i + 1, r) for i, r in enumerate(refs)]
    return "[" + ", ".join(body) + "]"


@SETTINGS
@given(key=st.sampled_from(["format", "name", "domain", "A", "provenance", "extra"]),
       attack=st.one_of(
           st.tuples(st.just("bomb"), st.integers(2, 9), st.integers(2, 10), st.booleans()),
           st.tuples(st.just("flow_depth"), st.integers(101, 20000)),
           st.tuples(st.just("block_depth"), st.integers(101, 1500))))   # 1500: the file stays under 4 MiB
def test_model_file_attacks_are_refused_fast_in_one_line(tmp_path_factory, key, attack):
    """Alias bombs (any key, sequence or mapping), deep nesting (flow or block): one ModelFileError line
    naming the file and a line, within two seconds and without expanding anything."""
    doc = copy.deepcopy(BASE)
    doc[key] = "PLACEHOLDER"
    text = yaml.safe_dump(doc, sort_keys=False)
    if attack[0] == "bomb":
        value = _bomb(*attack[1:])
    elif attack[0] == "flow_depth":
        value = "[" * attack[1] + "]" * attack[1]
    else:
        value = "".join("\n" + "  " * (i + 1) + "-" for i in range(attack[1])) + " 1"
    path = tmp_path_factory.mktemp("m") / "model.yaml"
    path.write_text(text.replace("PLACEHOLDER", value, 1))
    start = time.perf_counter()
    with pytest.raises(ModelFileError) as info:
        load_model(path)
    assert time.perf_counter() - start < 2.0
    message = str(info.value)
    one_line(message)
    assert message.startswith(f"model file {path}: ") and "line " in message and len(message) < 400, message


@pytest.mark.parametrize("content,words", [
    (b"format: kf_estimator/model/v1\nname: \"\xff\"\n", ["not UTF-8 text", "line 2"]),
    (None, ["bytes, over the bound of"]),
    (b"format: kf_estimator/model/v1\nformat: kf_estimator/model/v1\n", ["line 2", "duplicate key 'format'"]),
    (b"A: [[1.0e+400]]\n", ["line 1", "overflows a 64-bit float"]),
])
def test_unreadable_model_file_is_one_line(tmp_path, content, words):
    path = tmp_path / "model.yaml"
    if content is None:
        with path.open("wb") as fh:
            fh.truncate(2 * 2**30)
    else:
        path.write_bytes(content)
    with pytest.raises(ModelFileError) as info:
        load_model(path)
    one_line(str(info.value))
    assert str(path) in str(info.value)
    for w in words:
        assert w in str(info.value), str(info.value)


def test_params_file_with_a_mapping_alias_bomb_is_refused_by_the_loader(tmp_path):
    """What the nodes' params-file pre-check reads with: no 7.7 GB expansion, one line."""
    from kf_estimator.yamlio import YamlFileError, load_yaml_file

    f = tmp_path / "params.yaml"
    f.write_text("/**:\n  ros__parameters:\n    extra: " + _bomb(9, 9, mapping=True) + "\n")
    with pytest.raises(YamlFileError) as info:
        load_yaml_file(f, "params file")
    one_line(str(info.value))
    assert str(info.value).startswith(f"params file {f}: line 3") and "anchor" in str(info.value)


# -- params files ------------------------------------------------------------------------------
PARAM_KINDS = {
    "float": ["reorder_window", "sensor_timeout", "time_jump_threshold", "prediction_period", "flush_timeout",
              "diagnostics_period"],
    "int": ["correction_every", "horizon", "qos_depth"],
    "bool": ["steady_state", "use_model_gain"],
    "string": ["model_file", "qos", "mode", "frame_id"],
    "string_list": ["inputs", "outputs"],
    "float_list": ["Q", "R", "x0", "P0"],
}
BAD_BY_KIND = {
    "float": ["'fast'", "true", "[1.0, 2.0]", ".nan", ".inf"],
    "int": ["2.5", "'ten'", "true", "[1, 2]"],
    "bool": ["'yes please'", "1", "2.5"],
    "string": ["3", "2.5", "true", "['a', 'b']"],
    "string_list": ["3", "'/a:data'", "[1, 2]", "true"],
    "float_list": ["'abc'", "['a', 'b']", "true", "[.nan]"],
}
FOUND = {"'fast'": "string 'fast'", "true": "bool true", "[1.0, 2.0]": "array of 2", ".nan": "nan",
         ".inf": "inf", "2.5": "double 2.5", "'ten'": "string 'ten'", "[1, 2]": "array of 2",
         "'yes please'": "string 'yes please'", "1": "integer 1", "3": "integer 3", "['a', 'b']": "array of 2",
         "'/a:data'": "string '/a:data'", "'abc'": "string 'abc'", "[.nan]": "array of 1"}


def _bad_params() -> st.SearchStrategy:
    return st.sampled_from(sorted(PARAM_KINDS)).flatmap(
        lambda kind: st.tuples(st.sampled_from(PARAM_KINDS[kind]), st.sampled_from(BAD_BY_KIND[kind])))


def _main_error(capfd, params_file: Path) -> str:
    from kf_estimator.nodes.kalman_node import main

    capfd.readouterr()
    assert main(["kalman_node", "--ros-args", "--params-file", str(params_file)]) == 2
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("kalman_node: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(bad=_bad_params())
def test_bad_params_file_value_is_refused_naming_the_parameter(tmp_path_factory, capfd, bad):
    name, value = bad
    f = tmp_path_factory.mktemp("p") / "params.yaml"
    f.write_text(f"/**:\n  ros__parameters:\n    {name}: {value}\n")
    line = _main_error(capfd, f)
    assert f"parameter '{name}'" in line and "expected" in line, line
    assert FOUND[value] in line.split("found", 1)[1], line


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.from_regex(r"[a-z][a-z_]{3,15}", fullmatch=True))
def test_unknown_parameter_is_refused_by_name(tmp_path_factory, capfd, name):
    from kf_estimator.nodes.common_params import COMMON

    if name in {s.name for s in COMMON} | {"steady_state", "use_model_gain", "use_sim_time"}:
        return
    f = tmp_path_factory.mktemp("p") / "params.yaml"
    f.write_text(f"/**:\n  ros__parameters:\n    {name}: 1.0\n")
    assert f"unknown parameter '{name}'" in _main_error(capfd, f)


def test_mixed_type_list_names_the_parameter(tmp_path, capfd):
    f = tmp_path / "params.yaml"
    f.write_text("/**:\n  ros__parameters:\n    Q: [1, 'a']\n")
    assert "parameter 'Q'" in _main_error(capfd, f)


def _unstable_gain_model(tmp_path: Path) -> Path:
    doc = copy.deepcopy(BASE)
    doc["K"] = (20.0 * np.asarray(doc["K"])).tolist()
    A, K, C = np.asarray(doc["A"]), np.asarray(doc["K"]), np.asarray(doc["C"])
    assert np.max(np.abs(np.linalg.eigvals(A - K @ C))) > 1.0     # precondition: A - K C unstable
    path = tmp_path / "unstable_gain.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("case", ["unstable_predictor", "continuous_without_period", "pf_singular_R"])
def test_model_the_estimator_cannot_run_is_refused_at_start(tmp_path, capfd, case):
    """use_model_gain with an unstable A - K C; a continuous model without prediction_period; a particle
    filter on a singular R: one line naming the parameter/option and what was found."""
    from kf_estimator.nodes.kalman_node import main as kalman_main
    from kf_estimator.nodes.pf_node import main as pf_main

    main, prog = kalman_main, "kalman_node"
    if case == "unstable_predictor":
        body = f"model_file: {_unstable_gain_model(tmp_path)}\n    steady_state: true\n    use_model_gain: true"
        words = ["use_model_gain", "unstable", "spectral radius"]
    elif case == "continuous_without_period":
        body = f"model_file: {REPO / 'config/models/seed000_linsys1_continuous.yaml'}"
        words = ["continuous", "prediction_period"]
    else:
        main, prog = pf_main, "pf_node"
        body = "R: [0.0]\n    particles: 50"
        words = ["'R'", "positive definite", "0.0"]
    f = tmp_path / "params.yaml"
    f.write_text(f"/**:\n  ros__parameters:\n    {body}\n")
    capfd.readouterr()
    assert main([prog, "--ros-args", "--params-file", str(f)]) == 2
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith(f"{prog}: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:   # a tuple: any of these words
        assert any(a in lines[0] for a in (w if isinstance(w, tuple) else (w,))), lines[0]


# -- identify on bad CSVs and bags ---------------------------------------------------------------
def _identify(capfd, *args: str) -> tuple[int, list[str]]:
    from kf_estimator.identification.cli import main

    capfd.readouterr()
    rc = main(["--quiet", "--method", "arx", "--orders", "2", "2", "1", *args])
    err = capfd.readouterr().err
    assert "Traceback" not in err, err
    return rc, [ln for ln in err.splitlines() if ln.strip()]


CELL = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr),
                 st.sampled_from(["", "nan", "abc", "1e400", "--", " 3 "]), st.integers(-5, 5).map(str))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=st.lists(st.lists(CELL, min_size=0, max_size=4), min_size=0, max_size=30),
       header=st.sampled_from(["torque,speed", "speed,torque", "torque", "time,torque,speed", ""]))
def test_identify_on_a_fuzzed_csv_succeeds_or_gives_one_error_line(tmp_path_factory, capfd, rows, header):
    f = tmp_path_factory.mktemp("csv") / "data.csv"
    f.write_text("\n".join([header] + [",".join(r) for r in rows]) + "\n")
    rc, lines = _identify(capfd, "--data", str(f), "--input", "torque", "--output", "speed", "--ts", "0.005")
    assert rc in (0, 2)
    if rc == 2:
        errors = [ln for ln in lines if ln.startswith("identify: error:")]
        assert len(errors) == 1 and len(lines) == 1, lines



@pytest.mark.parametrize("content,args,words", [
    (b"torque,speed\n1,2\n3," + b"4" * 200_000 + b"\n", (), "field larger than field limit"),
    (None, (), "over the bound of"),
    (b"torque,speed,torque\n1,2,3\n", (), "names column 'torque' more than once"),
    (b"torque,speed\n1,2\n", ("--input", "speed"), "channel 'speed' is given as both an input and an output"),
    (b"torque,speed\n1,\xff\n", (), "not UTF-8 text (byte 0xff on line 2)"),
], ids=["200kB-field", "2GiB-sparse", "duplicate-header", "input-is-output", "non-utf8"])
def test_identify_on_a_csv_beyond_the_bounds_gives_one_error_line(tmp_path, capfd, content, args, words):
    f = tmp_path / "data.csv"
    if content is None:
        with f.open("wb") as fh:
            fh.truncate(2 * 2**30)
    else:
        f.write_bytes(content)
    rc, lines = _identify(capfd, "--data", str(f), "--input", "torque", "--output", "speed", "--ts", "0.005", *args)
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("identify: error: "), lines
    assert words in lines[0], lines[0]


def test_identify_reads_a_csv_with_a_utf8_bom(tmp_path, capfd):
    u, y, _ = simulate_linsys2(400, seed=5)
    f = tmp_path / "data.csv"
    rows = "".join(f"{a:.17g},{b:.17g}\n" for a, b in zip(u[:, 0], y[:, 0]))
    f.write_bytes(("torque,speed\n" + rows).encode("utf-8-sig"))
    rc, lines = _identify(capfd, "--data", str(f), "--input", "torque", "--output", "speed", "--ts", "0.005")
    assert rc == 0, lines


@pytest.fixture(scope="module")
def good_bags(tmp_path_factory) -> dict[str, Path]:
    u, y, _ = simulate_linsys2(300, seed=21)
    out = {}
    for storage in ("sqlite3", "mcap"):
        path = tmp_path_factory.mktemp("bags") / storage
        write_arm_bag(path, u, y, 0.005, storage=storage)
        out[storage] = path
    return out


def _channels(bag: Path) -> list[str]:
    return ["--data", str(bag), "--input", f"{TORQUE}:wrench.torque.z", "--output", f"{JOINTS}:velocity[0]"]


def test_identify_reads_the_good_bags(capfd, good_bags):
    for bag in good_bags.values():
        rc, lines = _identify(capfd, *_channels(bag))
        assert rc == 0, lines


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("fault,words", [
    ("truncated", ["bag '", ("damaged", "truncated", "malformed", "cannot be opened")]),
    ("missing_metadata", ["missing metadata.yaml"]),
    ("empty_topic", [JOINTS]),
    ("wrong_topic", ["no topic '/nowhere'"]),
])
def test_identify_on_a_bad_bag_gives_one_error_line(tmp_path, capfd, good_bags, storage, fault, words):
    bag = tmp_path / "bag"
    if fault == "empty_topic":
        u, y, _ = simulate_linsys2(50, seed=2)
        write_arm_bag(bag, u, y, 0.005, storage=storage, order=[(0, k) for k in range(50)])
    else:
        shutil.copytree(good_bags[storage], bag)
    data = next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    args = _channels(bag)
    if fault == "truncated":
        data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    elif fault == "missing_metadata":
        (bag / "metadata.yaml").unlink()
    elif fault == "wrong_topic":
        args = ["--data", str(bag), "--input", f"{TORQUE}:wrench.torque.z", "--output", "/nowhere:velocity[0]"]
    rc, lines = _identify(capfd, *args)
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("identify: error: "), lines
    for w in words:   # a tuple: any of these words
        assert any(a in lines[0] for a in (w if isinstance(w, tuple) else (w,))), lines[0]


def test_empty_list_in_params_file_is_refused(tmp_path):
    f = tmp_path / "params.yaml"
    f.write_text("/**:\n  ros__parameters:\n    R: []\n")
    proc = subprocess.Popen([sys.executable, "-m", "kf_estimator.nodes.kalman_node", "--ros-args", "--params-file",
                             str(f)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:            # it started: the bad value was accepted
        proc.kill()
        _, err = proc.communicate(timeout=5)
    assert proc.returncode == 2 and "parameter 'R'" in err, err
