"""The linter: `ruff check` over the repository passes (settings in ruff.toml)."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> str:
    beside = Path(sys.executable).with_name("ruff")
    found = str(beside) if beside.is_file() else shutil.which("ruff")
    if found is None:
        pytest.fail("ruff is not installed (scripts/setup.sh installs it into .venv)")
    return found


def test_ruff_check_passes() -> None:
    out = subprocess.run([_ruff(), "check", "--no-cache", str(ROOT)], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
