"""The bicycle's return-GP refits (fig5.8, ``bo.se_kernel=linear-ard``): L-BFGS steps and
seconds per fit as policies are added, for the ARD linear kernel with an output scale over
it (the code before 2026-12-23) and without (``linear-ard`` now), each fitted cold (from the
initial hyper-parameters, what the BO loop does) and warm (from the previous fit's, as
BoTorch's closed-loop tutorials refit; not an option of the library, see the last lines).

``N0`` uniformly random policies of the thesis's bicycle policy class (100 parameters, torque
T ∈ {−1, 0, 1}, γ = 0.99) are rolled out once each; the GP is refitted on the first
n = N0, N0 + STEP, …, N_MAX of ``N_MAX`` such policies, the way one BO iteration refits it
(``fit_return_gp``, BoTorch's ``fit_gpytorch_mll``, seeded). Printed per variant: steps of
every fit, total steps, seconds, and the mean over fits of the fitted log marginal
likelihood per observation (priors included; a warm start may end at another local maximum,
this says whether it is a worse one). The last lines are each variant's total steps and
seconds over the baseline's, the output-scaled kernel fitted cold, measured in this run.

Run: ``.venv/bin/python benchmarks/bench_bicycle_fit.py``.
"""

from __future__ import annotations

import os
import time
import warnings
from typing import Any

import numpy as np
import torch
from botorch.fit import fit_gpytorch_mll
from botorch.optim.fit import fit_gpytorch_mll_scipy
from gpytorch.kernels import Kernel, ScaleKernel
from gpytorch.mlls import ExactMarginalLogLikelihood

import bayesrl.inference.return_gp as return_gp_module
from bayesrl.experiments.policy_search import PolicySearchConfig, make_problem
from bayesrl.inference.return_gp import fit_return_gp
from bayesrl.models.return_gp import ARDLinearKernel, return_gp

torch.set_num_threads(1)

N0, STEP, N_MAX = 20, 2, 40
SEED = 1
VARIANTS = ("scaled-cold", "scaled-warm", "ard-cold", "ard-warm")

_steps: list[int] = []


def _counting_fit(mll: ExactMarginalLogLikelihood, **kwargs: Any) -> Any:
    def optimizer(mll: ExactMarginalLogLikelihood, **kw: Any) -> Any:
        result = fit_gpytorch_mll_scipy(mll, **kw)
        _steps.append(result.step)
        return result

    return fit_gpytorch_mll(mll, optimizer=optimizer, **kwargs)


def _warm_start(model: Any, previous: Any) -> None:
    """Copy ``previous``'s fitted kernel and noise parameters into ``model``."""
    with torch.no_grad():
        for (name, param), (old_name, old) in zip(
            model.named_parameters(), previous.named_parameters(), strict=True
        ):
            assert name == old_name and param.shape == old.shape, (name, old_name)
            param.copy_(old)


def _kernel(variant: str, dim: int) -> Kernel:
    base = ARDLinearKernel(dim)
    return ScaleKernel(base) if variant.startswith("scaled") else base


def run(variant: str, thetas: np.ndarray, returns: np.ndarray) -> dict[str, Any]:
    dim = thetas.shape[1]
    previous = None
    steps, lls = [], []
    start = time.perf_counter()
    for n in range(N0, N_MAX + 1, STEP):
        x = torch.as_tensor(thetas[:n], dtype=torch.float64)
        y = torch.as_tensor(returns[:n], dtype=torch.float64)[:, None]
        model = return_gp(x, y, _kernel(variant, dim))
        if variant.endswith("warm") and previous is not None:
            _warm_start(model, previous)
        del _steps[:]
        previous = fit_return_gp(model, seed=SEED + n)
        steps.append(sum(_steps))
        mll = ExactMarginalLogLikelihood(previous.likelihood, previous)
        previous.train()
        with torch.no_grad():
            lls.append(float(mll(previous(x), previous.train_targets)))
        previous.eval()
    return {"steps": steps, "seconds": time.perf_counter() - start, "ll": float(np.mean(lls))}


def main() -> None:
    config = PolicySearchConfig(env="bicycle", bicycle_torque=1.0, gamma=0.99)
    problem = make_problem(config)
    rng = np.random.default_rng(SEED)
    thetas = rng.uniform(-1.0, 1.0, size=(N_MAX, problem.policy.dim))
    returns = problem.run_policies(thetas, rng).mean_returns(problem.gamma)
    return_gp_module.fit_gpytorch_mll = _counting_fit  # count L-BFGS steps of the real fit
    results = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for variant in VARIANTS:
            load = " ".join(f"{v:.2f}" for v in os.getloadavg())
            results[variant] = r = run(variant, thetas, returns)
            print(
                f"{variant:12s} steps {r['steps']} total {sum(r['steps'])} "
                f"{r['seconds']:.1f} s  mean log-lik/obs {r['ll']:.3f}  (load {load})"
            )
    base = results["scaled-cold"]
    for variant in VARIANTS[1:]:
        r = results[variant]
        print(
            f"{variant} / scaled-cold: steps {sum(r['steps']) / sum(base['steps']):.3f}, "
            f"seconds {r['seconds'] / base['seconds']:.3f}"
        )


if __name__ == "__main__":
    main()
