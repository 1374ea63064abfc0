"""Bit-reproducible BO runs: a cell's numbers do not depend on the process that runs it.

torch seeds its global generator afresh in every process, and BoTorch's
``fit_gpytorch_mll`` draws from it when it retries a failed fit (hyper-parameters sampled
from their priors). ``fit_return_gp`` therefore forks and seeds the generator (docs/decisions.md,
"Bit-reproducible BBK runs").
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from linear_operator.utils.errors import NotPSDError

from bayesrl.inference.return_gp import fit_return_gp
from bayesrl.models.return_gp import return_gp, squared_exponential_kernel


def _fit_after_a_failed_attempt(seed: int | None, global_seed: int) -> torch.Tensor:
    """Fitted hyper-parameters of a GP whose first fit attempt fails (NotPSDError), so
    BoTorch retries from hyper-parameters sampled from their priors."""
    rng = np.random.default_rng(5)
    x = torch.as_tensor(rng.uniform(-1.0, 1.0, size=(8, 2)))
    y = torch.as_tensor(np.sin(3.0 * x.numpy()).sum(-1, keepdims=True))
    model = return_gp(x, y, squared_exponential_kernel(2, None))
    base = model.covar_module.base_kernel
    forward = base.forward
    calls = {"n": 0}

    def fails_once(*args: Any, **kwargs: Any) -> torch.Tensor:
        calls["n"] += 1
        if calls["n"] == 1:
            raise NotPSDError("first attempt fails")
        return forward(*args, **kwargs)

    base.forward = fails_once
    torch.manual_seed(global_seed)
    before = torch.get_rng_state()
    fit_return_gp(model, seed=seed)
    if seed is not None:
        assert torch.equal(torch.get_rng_state(), before), "the caller's generator moved"
    assert calls["n"] > 1
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def test_a_seeded_fit_ignores_the_global_torch_generator() -> None:
    # Unseeded, the retry's prior draws come from torch's global generator: different
    # global states give different fits (the cause of the irreproducible BBK runs).
    assert not torch.equal(
        _fit_after_a_failed_attempt(None, 0), _fit_after_a_failed_attempt(None, 1)
    )
    seeded = _fit_after_a_failed_attempt(3, 0)
    assert torch.equal(seeded, _fit_after_a_failed_attempt(3, 1))
    assert not torch.equal(seeded, _fit_after_a_failed_attempt(4, 0))


def test_torch_seeds_its_global_generator_per_process() -> None:
    """The premise: two fresh interpreters start torch's generator in different states."""
    code = "import torch; print(torch.initial_seed())"
    seeds = {
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout
        for _ in range(2)
    }
    assert len(seeds) == 2


# Planar arm, horizon 40, a small L-BFGS-B budget: 8 episodes, BBK fits from 1 to 7 points.
_CELL = [
    "--algorithms", "boa-bbk", "--runs", "1", "--seed", "0", "--quiet",
    "--set", "env=arm", "--set", "episodes=8", "--set", "eval_every=2",
    "--set", "eval_episodes=2", "--set", "horizon=40",
    "--set", "bo.acq.raw_samples=32", "--set", "bo.acq.restarts=2",
    "--set", "bo.acq.lbfgs_maxiter=30",
]  # fmt: skip


def test_a_bbk_cell_gives_the_same_curves_in_two_fresh_processes(tmp_path: Path) -> None:
    cli = str(Path(sys.executable).parent / "bayesrl")
    procs = [
        subprocess.Popen(
            [cli, "run", "policy-search", *_CELL, "--out", str(tmp_path / name)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name in ("a", "b")
    ]
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    first = (tmp_path / "a" / "curves.csv").read_bytes()
    assert first.count(b"\n") == 1 + 4
    assert first == (tmp_path / "b" / "curves.csv").read_bytes()
