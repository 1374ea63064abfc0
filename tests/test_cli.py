"""The ``bayesrl`` command line (the demo of the foundation)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from bayesrl.envs import ENVIRONMENTS
from bayesrl.experiments.cli import main


def test_demo_prints_a_row_per_environment(capsys) -> None:
    assert main(["demo", "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    for env_id in ENVIRONMENTS:
        assert env_id in out
    cartpole_row = next(line for line in out.splitlines() if "CartPole" in line)
    assert float(cartpole_row.split()[2]) > 1990.0  # reference controller balances with bonus


def test_demo_rejects_bad_episodes(capsys) -> None:
    assert main(["demo", "--episodes", "0"]) == 2
    assert "--episodes must be positive, got 0" in capsys.readouterr().err


def test_console_script_is_installed() -> None:
    bindir = __import__("pathlib").Path(sys.executable).parent
    result = subprocess.run([str(bindir / "bayesrl"), "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "demo" in result.stdout


def test_unknown_command_is_a_usage_error() -> None:
    with pytest.raises(SystemExit) as info:
        main(["fly"])
    assert info.value.code == 2
