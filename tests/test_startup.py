"""A clean start: importing bayesrl (and the CLI) prints no warning."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def _stderr(code: str, cache: Path) -> str:
    # A fresh cache directory: ArviZ warns on the first import of the day, stamped there.
    env = {**os.environ, "XDG_CACHE_HOME": str(cache), "PYTHONWARNINGS": "default"}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return done.stderr


def test_no_arviz_refactor_warning_on_import(tmp_path: Path) -> None:
    assert "ArviZ is undergoing" in _stderr("import arviz", tmp_path / "control")
    # The CLI imports the bayesrl package, and with it the filter, before anything else.
    stderr = _stderr("import bayesrl, pymc", tmp_path / "ours")
    assert "Warning" not in stderr, stderr
