"""The one-way layers of DESIGN.md, enforced by import-linter's contract in pyproject.toml.

envs → models → inference → policies → reports → experiments: every import, at module level
or inside a function, points down. The contract runs on the package as it is, and on a copy
with one upward import planted, which it must reject (so the check itself can fail).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(project: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(project / "src")}
    return subprocess.run(
        [str(LINT), "--no-cache"],
        cwd=project,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_no_module_imports_upward() -> None:
    result = _lint(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "1 kept, 0 broken" in result.stdout


@pytest.mark.parametrize(
    ("module", "upward"),
    [
        ("models/policy.py", "from bayesrl.policies import learners"),
        ("envs/core.py", "from bayesrl.models import policy"),
        ("reports/html.py", "from bayesrl.experiments import base"),
    ],
)
def test_the_contract_rejects_a_planted_upward_import(
    tmp_path: Path, module: str, upward: str
) -> None:
    shutil.copytree(ROOT / "src" / "bayesrl", tmp_path / "src" / "bayesrl")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / "src" / "bayesrl" / module
    # Inside a function, as the lazy imports that once hid a cycle were.
    target.write_text(target.read_text() + f"\n\ndef _planted() -> None:\n    {upward}\n")
    result = _lint(tmp_path)
    assert result.returncode != 0
    assert "BROKEN" in result.stdout or "broken" in result.stdout
