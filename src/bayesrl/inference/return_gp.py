"""Fitting the return GP of :mod:`bayesrl.models.return_gp` (thesis sec. 5.1.2, 5.2.3).

:func:`fit_return_gp` maximises the marginal likelihood with BoTorch's
``fit_gpytorch_mll`` over whatever hyper-parameters are free (output scale and noise
always; lengthscales or α when they were left free). For MBOA it also sets β, the weight of
the model-based mean, to its closed-form maximum-likelihood value before and after the
fit (sec. 5.2.3): β = yᵀ(K + σ²I)⁻¹m / mᵀ(K + σ²I)⁻¹m.
"""

from __future__ import annotations

import warnings

import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from gpytorch.mlls import ExactMarginalLogLikelihood

from bayesrl.inference.linear_dynamics import model_based_beta
from bayesrl.models.return_gp import ModelBasedMean


def _set_beta(model: SingleTaskGP, mean: ModelBasedMean) -> float:
    x = model.train_inputs[0]
    with torch.no_grad():
        m = ((mean.simulated(x) - mean.shift) / mean.scale).numpy()
        k = model.covar_module(x).to_dense().numpy()
        noise = float(model.likelihood.noise.squeeze())
    y = model.train_targets.detach().numpy()
    mean.beta = float(model_based_beta(y, m, k, noise))
    return mean.beta


def fit_return_gp(model: SingleTaskGP) -> SingleTaskGP:
    """Fit ``model``'s free hyper-parameters (and β for a model-based mean) in place."""
    mean = model.mean_module
    if isinstance(mean, ModelBasedMean):
        _set_beta(model, mean)
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    with warnings.catch_warnings():
        # Few, noisy returns often end L-BFGS early; the fit is still the best found.
        warnings.filterwarnings("ignore", message=".*[Oo]ptimization.*")
        fit_gpytorch_mll(mll)
    model.eval()
    if isinstance(mean, ModelBasedMean):
        _set_beta(model, mean)
    return model
