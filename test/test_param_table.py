"""docs/nodes.md's parameter tables are the ones generated from the nodes' ParamSpec tables."""
from __future__ import annotations

from pathlib import Path

import pytest

from kf_estimator.nodes.params import ParamSpec

DOC = Path(__file__).resolve().parents[1] / "docs" / "nodes.md"


def _between_markers(text: str) -> str:
    from kf_estimator.nodes.param_table import BEGIN, END

    assert text.count(BEGIN) == 1 and text.count(END) == 1, f"{DOC}: expected one {BEGIN} and one {END}"
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip("\n")


def test_docs_page_holds_the_generated_parameter_tables():
    """Regenerate with ``python -m kf_estimator.nodes.param_table`` when this fails."""
    from kf_estimator.nodes.param_table import markdown

    assert _between_markers(DOC.read_text(encoding="utf-8")) == markdown().strip("\n")


def test_every_parameter_of_every_node_is_in_the_tables():
    from kf_estimator.nodes.param_table import NODES, markdown

    page = markdown()
    for cls in NODES:
        for spec in cls.parameter_specs():
            assert f"| `{spec.name}` |" in page, (cls.NODE_NAME, spec.name)


def test_a_changed_spec_changes_the_table():
    """The table follows the specs: another default, bound or description shows."""
    from kf_estimator.nodes.param_table import table

    base = ParamSpec("gain", "float", 2.0, "a gain", minimum=0.0, strict=True)
    row = table([base]).splitlines()[-1]
    assert row == "| `gain` | `2.0` | a number > 0 | read-only | a gain |"
    other = table([ParamSpec("gain", "int", None, "x | y", optional=True, minimum=1, maximum=9,
                             runtime_changeable=True)]).splitlines()[-1]
    assert other == "| `gain` | unset | an integer in [1, 9] or unset | changeable | x \\| y |"


@pytest.mark.parametrize("value, text", [(None, "unset"), (False, "`false`"), ("", '`""`'),
                                         ([1.0, 2.0], "`[1.0, 2.0]`"), (("a",), '`["a"]`')])
def test_defaults_are_written_as_a_params_file_writes_them(value, text):
    from kf_estimator.nodes.param_table import format_value

    assert format_value(value) == text
