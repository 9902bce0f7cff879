"""The bounded YAML loader (kf_estimator.yamlio): the same documents as yaml.safe_load for what it
accepts (the shipped files, hypothesis-generated documents), and one fast KfEstimatorError line naming
the file, line and column for what it refuses (alias bombs, deep nesting, oversized or non-UTF-8
files, duplicate keys, overflowing numbers)."""
from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
import yaml
from conftest import REPO
from hypothesis import given, settings
from hypothesis import strategies as st

from kf_estimator.errors import KfEstimatorError
from kf_estimator.found import FOUND_LIMIT, found_repr
from kf_estimator.yamlio import MAX_BYTES, MAX_DEPTH, YamlFileError, load_yaml_file, load_yaml_text

BILLION_LAUGHS = "\n".join(
    ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    + [f"{c}: &{c} [{', '.join(['*' + p] * 9)}]" for p, c in zip("abcdefgh", "bcdefghi")]) + "\n"


def refused(text: str, *words: str) -> str:
    """The one-line message refusing ``text``, checked for ``words``; within a second."""
    start = time.perf_counter()
    with pytest.raises(YamlFileError) as info:
        load_yaml_text(text, "params file p.yaml")
    assert time.perf_counter() - start < 1.0
    message = str(info.value)
    assert isinstance(info.value, KfEstimatorError) and "\n" not in message and len(message) < 400, message
    assert message.startswith("params file p.yaml: "), message
    for w in words:
        assert w in message, message
    return message


@pytest.mark.parametrize("path", sorted((REPO / "config").rglob("*.yaml")), ids=lambda p: p.name)
def test_shipped_files_read_as_safe_load_reads_them(path: Path):
    assert load_yaml_file(path) == yaml.safe_load(path.read_text())


SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**63 - 1), st.text(max_size=20),
                    st.floats(allow_nan=False))
DOCS = st.recursive(SCALARS, lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids,
                                                                                       max_size=5), max_leaves=30)


@settings(max_examples=150, deadline=None)
@given(doc=DOCS, flow=st.booleans())
def test_accepted_documents_equal_safe_load(doc, flow):
    text = yaml.safe_dump(doc, default_flow_style=flow)
    assert load_yaml_text(text, "x") == yaml.safe_load(text)


def test_billion_laughs_is_refused_at_its_first_anchor():
    refused(BILLION_LAUGHS, "line 1, column 4", "anchor '&a'", "not accepted")


@pytest.mark.parametrize("text,where", [("a: 1\nb: &x [1]\n", "line 2, column 4"), ("a: [1, &y 2]", "column 8")])
def test_an_anchor_alone_is_refused(text, where):
    refused(text, where, "anchor")


def test_an_alias_without_anchor_is_refused():
    refused("a: *nowhere\n", "line 1, column 4", "alias")


@pytest.mark.parametrize("text", [
    "[" * 20000 + "]" * 20000,                                         # flow, libyaml's own bound
    "".join("  " * i + "-\n" for i in range(MAX_DEPTH + 1)) + "  " * (MAX_DEPTH + 1) + "1\n",   # block
    "".join("  " * i + f"k{i}:\n" for i in range(MAX_DEPTH + 1)) + "  " * (MAX_DEPTH + 1) + "v\n",
    "x: " + "- " * 20000 + "1\n",
])
def test_deep_nesting_is_refused_in_one_line(text):
    refused(text, "line")


def test_nesting_up_to_the_bound_is_read():
    text = "[" * MAX_DEPTH + "1" + "]" * MAX_DEPTH
    assert load_yaml_text(text, "x") == yaml.safe_load(text)


def test_duplicate_key_is_refused():
    refused("a: 1\nb:\n  c: 2\n  c: 3\n", "line 4, column 3", "duplicate key 'c'")


@pytest.mark.parametrize("text,words", [
    ("A: [[1.0, 1.0e+400]]", ["line 1, column 11", "'1.0e+400' overflows a 64-bit float"]),
    ("x: -2.5e+309", ["overflows"]),
    ("x: " + "9" * 2000, ["an integer of 2000 digits"]),
    ("t: 2020-13-45", ["cannot read the value '2020-13-45'", "month"]),
])
def test_numbers_beyond_range_are_refused(text, words):
    refused(text, *words)


def test_explicit_infinity_is_still_a_float():
    assert load_yaml_text("x: [.inf, -.inf]", "x") == {"x": [math.inf, -math.inf]}


@pytest.mark.parametrize("text,words", [
    ("a: [1, 2\nb: 3\n", ["not valid YAML", "line 2"]),
    ("a:\n\tb: 1\n", ["not valid YAML", "line 2, column 1"]),
    ("a: 1\n---\nb: 2\n", ["single document"]),
    ("a: \x00", ["control characters"]),
])
def test_syntax_errors_are_one_line(text, words):
    refused(text, *words)


def test_files_over_the_bound_are_refused_before_reading(tmp_path):
    big = tmp_path / "big.yaml"
    with big.open("wb") as fh:
        fh.truncate(2 * 2**30)                     # sparse: 2 GiB of NUL bytes, no disk used
    start = time.perf_counter()
    bound = rf"over the bound of {MAX_BYTES} bytes"
    with pytest.raises(YamlFileError, match=rf"params file .*big.yaml: 2147483648 bytes, {bound}"):
        load_yaml_file(big, "params file")
    assert time.perf_counter() - start < 1.0


def test_file_errors_name_the_file_line_and_column(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_bytes(b"name: ok\nunit: \"\xff\"\n")
    with pytest.raises(YamlFileError, match=r"^model file .*m.yaml: not UTF-8 text: byte 0xff at line 2, column 8$"):
        load_yaml_file(f, "model file")
    with pytest.raises(YamlFileError, match="no such file"):
        load_yaml_file(tmp_path / "none.yaml", "model file")
    with pytest.raises(YamlFileError, match="is a directory"):
        load_yaml_file(tmp_path, "model file")
    f.write_bytes(b"\xef\xbb\xbfa: 1\n")           # a UTF-8 BOM is not part of the document
    assert load_yaml_file(f) == {"a": 1}


@pytest.mark.parametrize("make", [lambda: "x" * 10**6, lambda: list(range(10**6)), lambda: [[list(range(10**5))]],
                                  lambda: {i: i for i in range(10**5)}, lambda: 10**5000, lambda: b"\x00" * 10**6],
                         ids=["str", "list", "nested", "dict", "huge-int", "bytes"])
def test_found_values_are_shown_bounded(make):
    value = make()
    start = time.perf_counter()
    text = found_repr(value)
    assert len(text) <= FOUND_LIMIT and time.perf_counter() - start < 0.1, text


def test_short_found_values_are_their_repr():
    for value in ("abc", 1.5, None, True, [1, 2], {"a": 1}):
        assert found_repr(value) == repr(value)


def test_pure_python_parsing_gives_the_same_results():
    """Without libyaml (PyYAML's pure-Python parser) the same documents and the same refusals."""
    import subprocess
    import sys

    script = (
        "import sys; sys.modules['yaml._yaml'] = None\n"
        "from kf_estimator import yamlio\n"
        "assert yamlio._PARSING[0].__name__ == 'Reader'\n"
        "for text in sys.argv[1:]:\n"
        "    try:\n"
        "        print(repr(yamlio.load_yaml_text(text, 'x')))\n"
        "    except yamlio.YamlFileError as exc:\n"
        "        print(exc)\n")
    texts = [BILLION_LAUGHS, "a: [1, 2.5, {b: c}]", "[" * 150 + "]" * 150, "a: 1\na: 2", "x: 1.0e+400"]
    proc = subprocess.run([sys.executable, "-c", script, *texts], capture_output=True, text=True, timeout=60,
                          cwd=REPO, check=False)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == ("x: line 1, column 4: anchor '&a': YAML anchors and aliases are not accepted "
                        "(write the value out)")
    assert lines[1] == repr({"a": [1, 2.5, {"b": "c"}]})
    assert lines[2] == "x: line 1, column 101: nesting deeper than 100 levels"
    assert lines[3] == "x: line 2, column 1: duplicate key 'a' in a mapping"
    assert lines[4] == "x: line 1, column 4: number '1.0e+400' overflows a 64-bit float (|x| > 1.8e308)"
