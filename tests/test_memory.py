"""Memory bounded (issue 14): big allocations are estimated and refused over the budget
before they are made, and every algorithm fits a sane cap at its defaults."""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bayesrl.errors import MemoryBudgetError
from bayesrl.experiments.cli import main
from bayesrl.experiments.policy_search import (
    ALGORITHMS,
    ENV_SPECS,
    PolicySearchConfig,
    inapplicable,
    make_problem,
    memory_estimate,
)
from bayesrl.policies.baselines.lspi import (
    LSPISettings,
    RBFBasis,
    Transitions,
    _LSTDQSystem,
    action_table,
    lspi,
    lspi_memory,
)
from bayesrl.utils import (
    MEMORY_BUDGET_ENV,
    check_memory,
    memory_budget,
    parse_bytes,
    physical_memory,
    use_memory_budget,
)

GiB = 2**30
#: The address-space cap of the subprocess runs: a sane cell (imports included, ~1.5 GiB
#: of address space, ~0.6 GiB resident) fits in it; LSPI's 66 GiB LSTDQ matrix on the arm
#: does not.
CAP = 4 * GiB


def test_every_algorithm_on_every_env_is_estimated_and_only_lspi_on_the_arm_is_huge() -> None:
    totals = {}
    for env in ENV_SPECS:
        config = PolicySearchConfig(env=env)
        skip = inapplicable(config)
        for algorithm in ALGORITHMS:
            if algorithm in skip:
                continue
            parts, advice = memory_estimate(config, algorithm)
            assert parts and all(v > 0 for v in parts.values()) and advice
            totals[env, algorithm] = sum(parts.values())
    assert len(totals) == 5 * 12 - 4  # mboa-hand applies to mountain car only
    assert totals["arm", "lspi"] > 60 * GiB  # 3 x (8 actions x 6562 features)^2 x 8 bytes
    others = {k: v for k, v in totals.items() if k != ("arm", "lspi")}
    assert max(others.values()) < 8 * GiB, max(others.items(), key=lambda kv: kv[1])


def test_lspi_estimate_matches_the_arrays_it_makes() -> None:
    """The LSTDQ matrix term is exactly 3 copies of the matrix LSPI builds."""
    config = PolicySearchConfig(env="acrobot")
    core = make_problem(config).core
    settings = LSPISettings(rbf_grid=2, max_samples=500, episodes_per_solve=1)
    basis = RBFBasis(settings.ranges_for(core), settings.rbf_grid, settings.rbf_width)
    k = len(action_table(core, settings.box_actions))
    n = 50
    rng = np.random.default_rng(0)
    samples = Transitions(
        features=basis.state_features(rng.normal(size=(n, 4))),
        actions=rng.integers(k, size=n),
        rewards=rng.normal(size=n),
        next_features=basis.state_features(rng.normal(size=(n, 4))),
        terminal=np.zeros(n, dtype=bool),
    )
    system = _LSTDQSystem(samples, k, 0.9, 1.0)
    parts = lspi_memory(settings, core)
    (matrix,) = (v for name, v in parts.items() if name.startswith("LSTDQ matrix"))
    assert matrix == 3 * system.a0.nbytes
    (kept,) = (v for name, v in parts.items() if name.startswith("kept transitions"))
    assert kept == 2 * (500 + 500) * 2 * samples.features.itemsize * samples.features.shape[1]


def test_blocked_rbf_features_equal_the_unblocked_ones() -> None:
    basis = RBFBasis(((-1.0, 1.0),) * 3, 3, 0.7)
    obs = np.random.default_rng(1).uniform(-1.2, 1.2, size=(5000, 3))
    z = 2.0 * (obs - basis.low) / (basis.high - basis.low) - 1.0
    rbf = np.exp(-np.sum(np.square(z[:, None, :] - basis.centres), axis=-1) / (2 * 0.7**2))
    rbf[rbf < 1e-30] = 0.0
    expected = np.concatenate([np.ones((5000, 1)), rbf], axis=1)
    assert np.array_equal(basis.state_features(obs), expected)
    assert basis.state_features(obs.reshape(50, 100, 3)).shape == (50, 100, 28)


def test_lspi_itself_refuses_before_allocating() -> None:
    problem = make_problem(PolicySearchConfig(env="arm"))
    with use_memory_budget(8 * GiB), pytest.raises(MemoryBudgetError) as caught:
        lspi(problem, LSPISettings(), np.random.default_rng(0))
    message = str(caught.value)
    assert message.startswith("lspi on PlanarArmCore would need about ")
    assert "LSTDQ matrix (52496 x 52496, 3 copies)" in message
    assert "over the memory budget of 8.0 GiB; lower lspi.rbf_grid" in message


def test_the_cli_refuses_lspi_on_the_arm_up_front(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    argv = ["run", "policy-search", "--algorithms", "lspi", "--set", "env=arm", "--out", str(out)]
    assert main([*argv, "--memory-budget", "16G"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "lspi on policy-search with these settings would need about 82.2 GiB" in err
    assert "over the memory budget of 16.0 GiB; lower lspi.rbf_grid" in err
    assert not out.exists()
    smaller = PolicySearchConfig(env="arm", lspi=LSPISettings(rbf_grid=2))
    assert sum(memory_estimate(smaller, "lspi")[0].values()) < 1 * GiB  # the advice works


def test_the_budget_is_a_setting_with_a_machine_default(monkeypatch, tmp_path: Path, capsys):
    monkeypatch.delenv(MEMORY_BUDGET_ENV, raising=False)
    assert memory_budget() == int(0.5 * physical_memory())
    monkeypatch.setenv(MEMORY_BUDGET_ENV, "3G")
    assert memory_budget() == 3 * GiB
    with use_memory_budget(2**20):
        assert memory_budget() == 2**20
    assert memory_budget() == 3 * GiB
    assert parse_bytes("x", "1.5g") == int(1.5 * GiB) and parse_bytes("x", "512MiB") == 2**29
    with pytest.raises(MemoryError, match=r"w would need about 2.0 KiB \(a 2.0 KiB\)"):
        check_memory("w", {"a": 2048.0}, "lower a", budget=1024)
    argv = ["run", "policy-search", "--algorithms", "random-search", "--set", "env=bicycle"]
    assert main([*argv, "--out", str(tmp_path / "a"), "--memory-budget", "1M"]) == 2
    err = capsys.readouterr().err
    assert "roll-out records (32 episodes x 60000 steps)" in err and "1.0 MiB" in err
    assert main([*argv, "--out", str(tmp_path / "b"), "--memory-budget", "lots"]) == 2
    assert "--memory-budget must be a size such as 8G" in capsys.readouterr().err


def _capped(argv: list[str]) -> subprocess.CompletedProcess[str]:
    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (CAP, CAP))

    return subprocess.run(
        [sys.executable, "-m", "bayesrl.experiments.cli", *argv],
        capture_output=True,
        text=True,
        preexec_fn=cap,
        timeout=600,
    )


ONE_ITERATION = ["--set", "episodes=5", "--set", "eval_every=5", "--set", "eval_episodes=1"]


def test_lspi_on_the_arm_at_its_defaults_is_refused_under_a_memory_cap(tmp_path: Path) -> None:
    """The issue's OOM: before, LSPI asked for the 22 GB matrix and died (MemoryError under
    the cap, the OOM killer without one)."""
    result = _capped(
        [
            "run",
            "policy-search",
            "--algorithms",
            "lspi",
            "--set",
            "env=arm",
            *ONE_ITERATION,
            "--quiet",
            "--out",
            str(tmp_path / "r"),
        ]
    )
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stderr.count("\n") == 1 and "lower lspi.rbf_grid" in result.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(("env", "algorithm"), [("bicycle", "lspi"), ("bicycle", "random-search")])
def test_a_default_cell_fits_the_memory_cap(env: str, algorithm: str, tmp_path: Path) -> None:
    """One iteration at the defaults (one LSPI solve of 5 bicycle episodes with the 244
    features; the first 5 random policies on the bicycle, 32 x 60000-step records
    reserved) under the 4 GiB cap."""
    result = _capped(
        [
            "run",
            "policy-search",
            "--algorithms",
            algorithm,
            "--set",
            f"env={env}",
            *ONE_ITERATION,
            "--quiet",
            "--out",
            str(tmp_path / "r"),
        ]
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "r" / "cells" / f"{algorithm}__run000.json").exists()
