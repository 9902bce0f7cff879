"""The model file contract (kf_estimator/model/v1): round trip and one test per validation rule."""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from kf_estimator.model import ModelFileError, load_model, model_from_dict, model_to_dict, save_model
from kf_estimator.model.statespace import Parameter, StateSpaceModel

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "config" / "models").glob("*.yaml"))


def base_doc() -> dict:
    """A valid 2-state, 1-input, 1-output discrete innovations-form model document."""
    return {
        "format": "kf_estimator/model/v1",
        "name": "t",
        "domain": "discrete",
        "Ts": 0.01,
        "inputs": [{"name": "u", "unit": "N"}],
        "outputs": [{"name": "y", "unit": "m"}],
        "A": [[0.9, 0.1], [0.0, 0.8]],
        "B": [[0.0], [1.0]],
        "C": [[1.0, 0.0]],
        "D": [[0.0]],
        "K": [[0.1], [0.2]],
        "noise_variance": [[0.5]],
        "provenance": {"method": "test"},
    }


def refused(doc: dict, *needles: str) -> str:
    with pytest.raises(ModelFileError) as info:
        model_from_dict(doc, "model file x.yaml")
    text = str(info.value)
    for needle in needles:
        assert needle in text, f"{needle!r} not in {text!r}"
    return text


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_models_round_trip(path: Path, tmp_path: Path) -> None:
    model = load_model(path)
    out = tmp_path / "m.yaml"
    save_model(model, out)
    again = load_model(out)
    for key in ("A", "B", "C", "D", "K", "noise_variance", "Q", "R", "N", "G", "x0", "P0"):
        a, b = getattr(model, key), getattr(again, key)
        assert (a is None) == (b is None), key
        if a is not None:
            assert np.array_equal(a, b), key  # identical, not just close
    assert again.Ts == model.Ts and again.domain == model.domain
    assert again.inputs == model.inputs and again.outputs == model.outputs
    assert [vars(p) for p in again.parameters] == [vars(p) for p in model.parameters]
    assert again.polynomial == model.polynomial and again.provenance == model.provenance


def test_round_trip_exact_floats(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    A = rng.standard_normal((3, 3)) * 0.3
    L = rng.standard_normal((3, 3))
    model = StateSpaceModel(A=A, B=rng.standard_normal((3, 2)), C=rng.standard_normal((2, 3)), D=np.zeros((2, 2)),
                            Ts=1 / 3, Q=L @ L.T, R=np.diag([1e-7, 3.3]), x0=rng.standard_normal(3), P0=np.eye(3) / 7,
                            parameters=[Parameter("k", 1 / 3, 1e-3, 0.0, np.inf, False)])
    save_model(model, tmp_path / "m.yaml")
    back = load_model(tmp_path / "m.yaml")
    assert np.array_equal(back.A, model.A) and np.array_equal(back.Q, model.Q) and np.array_equal(back.x0, model.x0)
    assert back.Ts == 1 / 3 and back.parameters[0].max == np.inf


def test_valid_document_loads() -> None:
    model = model_from_dict(base_doc())
    assert (model.n, model.m, model.p) == (2, 1, 1) and model.has_innovations_form


def test_missing_key() -> None:
    doc = base_doc(); del doc["C"]
    refused(doc, "'C'", "missing")


def test_unknown_top_level_key() -> None:
    doc = base_doc(); doc["Kalman"] = 1
    refused(doc, "Kalman", "extra")


def test_wrong_format() -> None:
    doc = base_doc(); doc["format"] = "v0"
    refused(doc, "'format'", "kf_estimator/model/v1", "v0")


def test_bad_domain() -> None:
    doc = base_doc(); doc["domain"] = "hybrid"
    refused(doc, "'domain'", "hybrid")


def test_discrete_without_ts() -> None:
    doc = base_doc(); del doc["Ts"]
    refused(doc, "'Ts'", "discrete", "None")


def test_discrete_with_nonpositive_ts() -> None:
    doc = base_doc(); doc["Ts"] = -0.1
    refused(doc, "'Ts'", "-0.1")


def test_continuous_with_ts() -> None:
    doc = base_doc(); doc["domain"] = "continuous"
    refused(doc, "'Ts'", "continuous")


@pytest.mark.parametrize("key,value,expect", [
    ("A", [[1.0, 0.0]], "square"),
    ("B", [[1.0], [0.0], [2.0]], "2 x 1"),
    ("C", [[1.0, 0.0, 0.0]], "1 x 2"),
    ("D", [[0.0, 1.0]], "1 x 1"),
    ("K", [[0.1, 0.2]], "2 x 1"),
    ("noise_variance", [[1.0, 0.0], [0.0, 1.0]], "1 x 1"),
])
def test_wrong_shape_names_key_expected_and_found(key: str, value: list, expect: str) -> None:
    doc = base_doc(); doc[key] = value
    refused(doc, f"'{key}'", expect)


def test_ragged_matrix() -> None:
    doc = base_doc(); doc["A"] = [[1.0, 0.0], [1.0]]
    refused(doc, "'A'", "ragged")


def test_non_numeric_entry() -> None:
    doc = base_doc(); doc["A"][1][0] = "x"
    refused(doc, "'A'", "[1][0]", "number")


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_entry(bad: float) -> None:
    doc = base_doc(); doc["B"][1][0] = bad
    refused(doc, "'B'", "finite")


def test_noise_missing_entirely() -> None:
    doc = base_doc(); del doc["K"]; del doc["noise_variance"]
    refused(doc, "no noise description")


def test_innovations_form_needs_both() -> None:
    doc = base_doc(); del doc["noise_variance"]
    refused(doc, "'noise_variance'", "both")


def test_process_form_needs_both() -> None:
    doc = base_doc(); doc["Q"] = [[1.0, 0.0], [0.0, 1.0]]
    refused(doc, "'R'", "both")


def test_non_symmetric_covariance() -> None:
    doc = base_doc(); doc["Q"] = [[1.0, 0.5], [0.0, 1.0]]; doc["R"] = [[1.0]]
    refused(doc, "'Q'", "symmetric")


def test_not_psd_covariance() -> None:
    doc = base_doc(); doc["noise_variance"] = [[-1.0]]
    refused(doc, "'noise_variance'", "positive semi-definite", "-1")


def test_joint_noise_not_psd_with_cross_term() -> None:
    doc = base_doc(); doc["Q"] = [[1.0, 0.0], [0.0, 1.0]]; doc["R"] = [[1.0]]; doc["N"] = [[2.0], [0.0]]
    refused(doc, "'N'", "positive semi-definite")


def test_noise_input_matrix_sets_q_size() -> None:
    doc = base_doc(); doc["G"] = [[1.0], [0.0]]; doc["Q"] = [[1.0, 0.0], [0.0, 1.0]]; doc["R"] = [[1.0]]
    refused(doc, "'Q'", "1 x 1", "2 x 2")
    doc["Q"] = [[2.0]]
    assert model_from_dict(doc).noise().G.shape == (2, 1)


def test_x0_length_and_p0_psd() -> None:
    doc = base_doc(); doc["x0"] = [0.0, 0.0, 0.0]
    refused(doc, "'x0'", "2")
    doc = base_doc(); doc["P0"] = [[1.0, 2.0], [2.0, 1.0]]
    refused(doc, "'P0'", "positive semi-definite")


def test_signals_must_be_named_and_unique() -> None:
    doc = base_doc(); doc["outputs"] = [{"unit": "m"}]
    refused(doc, "'outputs[0]'", "name")
    doc = base_doc(); doc["inputs"] = [{"name": "u"}, {"name": "u"}]
    doc["B"] = [[0.0, 0.0], [1.0, 1.0]]; doc["D"] = [[0.0, 0.0]]
    refused(doc, "'inputs'", "unique")


def test_input_count_defines_b_width() -> None:
    doc = base_doc(); doc["inputs"].append({"name": "u2"})
    refused(doc, "'B'", "2 x 2", "2 x 1")


@pytest.mark.parametrize("field,value,expect", [
    ("value", "big", "number"),
    ("std", -1.0, ">= 0"),
    ("fixed", "yes", "true or false"),
    ("value", 5.0, "within [min, max]"),
    ("colour", 1, "unknown keys"),
])
def test_parameter_rules(field: str, value: object, expect: str) -> None:
    doc = base_doc()
    doc["parameters"] = [{"name": "k", "value": 1.0, "std": 0.1, "min": 0.0, "max": 2.0, "fixed": False}]
    doc["parameters"][0][field] = value
    refused(doc, "parameters[0]", expect)


def test_sub_mappings_must_be_mappings() -> None:
    doc = base_doc(); doc["provenance"] = "matlab"
    refused(doc, "'provenance'", "mapping")


def test_integers_accepted_as_floats() -> None:
    doc = base_doc(); doc["A"] = [[1, 0], [0, 1]]; doc["Ts"] = 1
    model = model_from_dict(doc)
    assert model.A.dtype == float and model.Ts == 1.0


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="no such file"):
        load_model(tmp_path / "absent.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("A: [1, 2\n")
    with pytest.raises(ModelFileError, match="not valid YAML"):
        load_model(bad)
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ModelFileError, match="mapping at the top level"):
        load_model(bad)


def test_save_refuses_invalid_model(tmp_path: Path) -> None:
    model = model_from_dict(base_doc())
    model.noise_variance = np.array([[-2.0]])
    with pytest.raises(ModelFileError, match="noise_variance"):
        save_model(model, tmp_path / "x.yaml")
    assert not (tmp_path / "x.yaml").exists()


def test_yaml_on_disk_is_plain_and_readable(tmp_path: Path) -> None:
    save_model(model_from_dict(base_doc()), tmp_path / "m.yaml")
    doc = yaml.safe_load((tmp_path / "m.yaml").read_text())
    assert doc["A"] == [[0.9, 0.1], [0.0, 0.8]] and doc["format"] == "kf_estimator/model/v1"
    assert copy.deepcopy(model_to_dict(model_from_dict(doc))) == doc


# -- numbers, sample time and size bounds (kf_estimator.model.limits) ------------------------------
@pytest.mark.parametrize("ts,words", [
    (1e-12, ["1e-06 s <= Ts <= 3600 s", "found 1e-12"]),
    (1e300, ["found 1e+300"]),
    (3600.5, ["found 3600.5"]),
    (1.0005e-6, ["1 ns grid", "1000.500 ns"]),
    (float("inf"), ["finite", "inf"]),
    (True, ["number", "bool"]),
    ("1e-3", ["str '1e-3'", "1.0e-3"]),
    (10**400, ["overflow"]),
], ids=["1e-12", "1e300", "3600.5", "off-grid", "inf", "bool", "text", "10^400"])
def test_sample_time_outside_range_or_off_the_nanosecond_grid_is_refused(ts, words) -> None:
    doc = base_doc(); doc["Ts"] = ts
    refused(doc, "key 'Ts'", *words)


@pytest.mark.parametrize("ts", [1e-6, 0.005, 1 / 3, 1 / 300, 3600.0, 2])
def test_sample_times_on_the_grid_are_kept_exactly(ts) -> None:
    doc = base_doc(); doc["Ts"] = ts
    assert model_from_dict(doc).Ts == float(ts)


@pytest.mark.parametrize("key,where", [("A", (0, 1)), ("C", (0, 0)), ("K", (1, 0)), ("noise_variance", (0, 0))])
def test_integer_beyond_the_float_range_is_an_overflow_naming_the_entry(key, where) -> None:
    doc = base_doc(); doc[key][where[0]][where[1]] = 10**400
    refused(doc, f"key '{key}' entry [{where[0]}][{where[1]}]", "64-bit float range", "overflow")


def test_every_number_goes_through_one_conversion() -> None:
    """Parameters and x0 give the same message as matrix entries for the same bad value."""
    for key, put in (("A", lambda d: d["A"][0].__setitem__(0, "abc")),
                     ("x0", lambda d: d.__setitem__("x0", [0.0, "abc"])),
                     ("parameters[0].value", lambda d: d.__setitem__("parameters", [{"name": "a", "value": "abc"}]))):
        doc = base_doc(); put(doc)
        assert refused(doc, f"key '{key}'").endswith("expected a number, found str 'abc'")


@pytest.mark.parametrize("n,key", [(101, "A"), (1000, "A")])
def test_more_states_than_the_bound_are_refused_before_conversion(n, key) -> None:
    from kf_estimator.model.limits import MAX_STATES

    doc = base_doc()
    doc["A"] = [[0.0] * n for _ in range(n)]
    assert n > MAX_STATES
    import time

    start = time.perf_counter()
    refused(doc, f"key '{key}'", f"at most {MAX_STATES} states", f"found {n}")
    assert time.perf_counter() - start < 0.5


def test_models_at_the_state_bound_are_accepted() -> None:
    from kf_estimator.model.limits import MAX_STATES

    n = MAX_STATES
    doc = base_doc()
    doc.update(A=(0.5 * np.eye(n)).tolist(), B=[[1.0]] * n, C=[[1.0] * n], K=[[0.1]] * n)
    assert model_from_dict(doc).A.shape == (n, n)


@pytest.mark.parametrize("key,count,bound", [("inputs", 101, "MAX_INPUTS"), ("outputs", 101, "MAX_OUTPUTS")])
def test_more_inputs_or_outputs_than_the_bound_are_refused(key, count, bound) -> None:
    import kf_estimator.model.limits as limits

    doc = base_doc(); doc[key] = [f"s{i}" for i in range(count)]
    refused(doc, f"key '{key}'", f"at most {getattr(limits, bound)} {key}", f"found {count}")


HUGE = {"list": ["lol" * 10] * 10**6, "mapping": {"lol": ["lol"] * 10**6}, "string": "lol" * 10**6}


@pytest.mark.parametrize("key,kind", [(k, v) for k in ("format", "name", "domain") for v in HUGE
                                      if not (k == "name" and v == "string")])   # any string is a valid name
def test_huge_found_values_are_shown_bounded(key, kind) -> None:
    doc = base_doc(); doc[key] = HUGE[kind]
    text = refused(doc, f"key '{key}'")
    assert len(text) < 300, text
