"""The documentation's promises: links resolve, the README stays one screen, its commands and
executables match the repository (setup.py's EXECUTABLES, scripts/)."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
PAGES = [README, *sorted((REPO / "docs").glob("*.md"))]
README_LIMIT = 15_000
SETUP_COMMANDS = {"scripts/demo.sh", "scripts/test.sh"}

_FENCE = re.compile(r"^```.*?^```", re.DOTALL | re.MULTILINE)
_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[[^\]\n]*\]\(([^)\s]+)\)")
_HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*$", re.MULTILINE)


def prose(text: str) -> str:
    """``text`` without fenced code blocks and inline code (their brackets are not links)."""
    return _CODE.sub("", _FENCE.sub("", text))


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces -> hyphens."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Anchors of every heading of the markdown file ``path``."""
    return {slug(h) for h in _HEADING.findall(_FENCE.sub("", path.read_text(encoding="utf-8")))}


def relative_links(path: Path) -> list[tuple[str, Path, str]]:
    """(link text, target file, anchor) of every relative link in ``path``."""
    out = []
    for target in _LINK.findall(prose(path.read_text(encoding="utf-8"))):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):     # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        resolved = path if not file_part else (path.parent / file_part).resolve()
        out.append((target, resolved, anchor))
    return out


def test_pages_exist() -> None:
    names = {p.name for p in PAGES}
    for page in ("index.md", "identification.md", "model_file.md", "time.md", "tools.md", "examples.md",
                 "estimators.md", "reliability.md", "nodes.md", "install.md"):
        assert page in names, f"docs/{page} is missing"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(page: Path) -> None:
    broken = []
    for target, resolved, anchor in relative_links(page):
        if not resolved.exists():
            broken.append(target)
            continue
        if anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            broken.append(f"{target} (no heading with anchor '{anchor}')")
    assert not broken, f"{page.relative_to(REPO)}: broken links {broken}"


def test_slug_rule() -> None:
    assert slug("Choosing the model (order, focus, candidate)") == "choosing-the-model-order-focus-candidate"
    assert slug("Multi-rate: prediction every step, correction every N-th step") == \
        "multi-rate-prediction-every-step-correction-every-n-th-step"
    assert slug("replay: a node on a bag in one process") == "replay-a-node-on-a-bag-in-one-process"


def test_link_finder_sees_links_and_skips_code() -> None:
    text = "see [a](docs/a.md) and ![img](img/x.png#frag)\n```\n[b](nope.md)\n```\n`[c](nope2.md)`"
    assert _LINK.findall(prose(text)) == ["docs/a.md", "img/x.png#frag"]


def test_readme_is_short() -> None:
    size = len(README.read_text(encoding="utf-8"))
    assert size < README_LIMIT, f"README.md has {size} characters, the limit is {README_LIMIT}"


def test_readme_names_exactly_the_two_setup_commands() -> None:
    commands = set(re.findall(r"\bbash\s+(\S+\.sh)\b", README.read_text(encoding="utf-8")))
    assert commands == SETUP_COMMANDS, (f"README.md: set-up commands {sorted(commands)}, "
                                        f"expected {sorted(SETUP_COMMANDS)}")
    for script in SETUP_COMMANDS:
        assert (REPO / script).is_file(), f"{script} does not exist"


def setup_executables() -> set[str]:
    """The keys of ``EXECUTABLES`` in setup.py, read without running setup()."""
    tree = ast.parse((REPO / "setup.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "EXECUTABLES" for t in node.targets):
            return set(ast.literal_eval(node.value))
    raise AssertionError("setup.py: no EXECUTABLES assignment")


def readme_executables_table() -> set[str]:
    """The executables listed in the first column of the README's '## Executables' table."""
    text = README.read_text(encoding="utf-8")
    match = re.search(r"^## Executables\s*$(.*?)(?=^## )", text, re.DOTALL | re.MULTILINE)
    assert match, "README.md: no '## Executables' section"
    return set(re.findall(r"^\|\s*`([^`]+)`\s*\|", match.group(1), re.MULTILINE))


def test_readme_executables_table_matches_setup() -> None:
    listed, installed = readme_executables_table(), setup_executables()
    assert installed, "setup.py: EXECUTABLES is empty"
    assert installed <= listed, f"README.md executables table misses {sorted(installed - listed)}"
    assert listed <= installed, f"README.md executables table lists unknown {sorted(listed - installed)}"
