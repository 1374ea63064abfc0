"""Fitting the return GP of :mod:`bayesrl.models.return_gp` (thesis sec. 5.1.2, 5.2.3).

:func:`fit_return_gp` maximises the marginal likelihood with BoTorch's
``fit_gpytorch_mll`` over whatever hyper-parameters are free (output scale and noise
always; lengthscales or α when they were left free). For MBOA it also sets β, the weight of
the model-based mean, to its closed-form maximum-likelihood value before and after the
fit (sec. 5.2.3): β = yᵀ(K + σ²I)⁻¹m / mᵀ(K + σ²I)⁻¹m. If every attempt fails while a
behaviour kernel's α is free, α is kept at its starting value and the rest is refitted,
with a ``RuntimeWarning``.

Reproducibility: when an attempt fails, BoTorch's ``fit_gpytorch_mll`` retries from
hyper-parameters drawn from their priors (``sample_all_priors``, e.g. the output scale's
Gamma prior) with torch's *global* generator, which torch seeds afresh in every process.
Two processes running the same BO cell then fit different GPs at the first retried fit and
diverge from there. :func:`fit_return_gp` therefore takes a ``seed`` and runs the fit under
``torch.random.fork_rng`` seeded with it (the caller's generator state is restored), so a
fit is a function of its data, its starting hyper-parameters and the seed (docs/decisions.md).
"""

from __future__ import annotations

import copy
import warnings

import numpy as np
import torch
from botorch.exceptions.errors import ModelFittingError
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from gpytorch.mlls import ExactMarginalLogLikelihood

from bayesrl.inference.linear_dynamics import model_based_beta
from bayesrl.models.return_gp import BehaviourKernel, ModelBasedMean, PooledBehaviourKernel


def _set_beta(model: SingleTaskGP, mean: ModelBasedMean) -> float:
    """β by :func:`model_based_beta`, except where the data say nothing about it.

    When the standardised m(θ_i) are all exactly 0 — every evaluated policy's simulated
    return equals the mean observed return, as when the first policy fails in the world and
    in the models alike (mountain car: −400 in both) — the likelihood is flat in β, and β
    keeps its value: 1 (the simulator trusted) until the data can weigh it.
    """
    x = model.train_inputs[0]
    with torch.no_grad():
        m = ((mean.simulated(x) - mean.shift) / mean.scale).numpy()
        k = model.covar_module(x).to_dense().numpy()
        noise = float(model.likelihood.noise.squeeze())
    if not np.any(m):
        return mean.beta
    y = model.train_targets.detach().numpy()
    mean.beta = float(model_based_beta(y, m, k, noise))
    return mean.beta


def _fit(mll: ExactMarginalLogLikelihood) -> None:
    with warnings.catch_warnings():
        # Few, noisy returns often end L-BFGS early; the fit is still the best found.
        warnings.filterwarnings("ignore", message=".*[Oo]ptimization.*")
        fit_gpytorch_mll(mll)


def fit_return_gp(model: SingleTaskGP, seed: int | None = None) -> SingleTaskGP:
    """Fit ``model``'s free hyper-parameters (and β for a model-based mean) in place.

    Args:
        model: the return GP, e.g. from :func:`bayesrl.models.return_gp.return_gp`.
        seed: seeds torch's generator for the fit's random restarts (BoTorch's retries
            from prior samples), forked so the caller's state is untouched; None draws them
            from torch's global generator, not reproducible across processes.
    """
    if seed is None:
        return _fit_return_gp(model)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _fit_return_gp(model)


def _fit_return_gp(model: SingleTaskGP) -> SingleTaskGP:
    mean = model.mean_module
    if isinstance(mean, ModelBasedMean):
        _set_beta(model, mean)
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    start = copy.deepcopy(model.state_dict())
    try:
        _fit(mll)
    except ModelFittingError:
        # A behaviour kernel's α fitted jointly can drive the Gram matrix to where every
        # retry of BoTorch's fallback fails (docs/decisions.md); keep α at its starting
        # value (the median heuristic) and fit the rest.
        free = [
            m
            for m in model.modules()
            if isinstance(m, BehaviourKernel | PooledBehaviourKernel) and m.raw_alpha.requires_grad
        ]
        if not free:
            raise
        model.load_state_dict(start)
        for kernel in free:
            kernel.raw_alpha.requires_grad_(False)
        warnings.warn(
            "fitting the behaviour kernel's alpha failed; kept alpha at its starting value",
            RuntimeWarning,
            stacklevel=2,
        )
        _fit(mll)
    model.eval()
    if isinstance(mean, ModelBasedMean):
        _set_beta(model, mean)
    return model
