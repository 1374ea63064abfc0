"""A sampler-free reference posterior for the preference likelihood (ch. 6).

Importance sampling from the prior with fresh simulations (no bank, no MCMC), consistent as
the number of prior draws and simulations grows: what the samplers of
:mod:`bayesrl.inference.preference` are checked against, in the tests and in
``benchmarks/bench_preference.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import special

from bayesrl.inference.preference_bank import BankSpec, simulated_dissimilarity
from bayesrl.models.policy import log_softmax
from bayesrl.models.preference import (
    PRIOR_MU,
    PRIOR_SIGMA,
    SIGMA_R,
    TrajectoryPreferenceQuery,
)
from bayesrl.utils import FloatArray


@dataclass(frozen=True)
class WeightedSample:
    """Importance-weighted draws: ``thetas`` ``P x d`` and normalised ``weights`` ``P``."""

    thetas: FloatArray
    weights: FloatArray

    @property
    def mean(self) -> FloatArray:
        return self.weights @ self.thetas

    @property
    def sd(self) -> FloatArray:
        centred = self.thetas - self.mean
        return np.sqrt(self.weights @ (centred * centred))

    @property
    def ess(self) -> float:
        """Kish's effective sample size 1 / Σ w²."""
        return float(1.0 / np.sum(self.weights**2))


def reference_posterior(
    spec: BankSpec,
    queries: list[TrajectoryPreferenceQuery],
    y: NDArray[np.int64],
    n_prior: int,
    n_sims: int,
    rng: np.random.Generator,
    prior_mu: float = PRIOR_MU,
    prior_sigma: float = PRIOR_SIGMA,
    sigma_r: float = SIGMA_R,
) -> WeightedSample:
    """A sampler-free reference: importance sampling from the prior with fresh simulations.

    θ_p ~ N(μ, σ² I), p = 1 … n_prior; weight ∝ Π_q Φ((2y_q − 1)(d̂_j − d̂_i)/σ_r) with d̂ the
    Monte-Carlo estimate of :func:`simulated_dissimilarity` (``n_sims`` trajectories per
    policy and query, no bank). Consistent as n_prior, n_sims → ∞, so it checks the bank
    likelihood and the sampler together.
    """
    thetas = prior_mu + prior_sigma * rng.standard_normal((n_prior, spec.policy.dim))
    chunk = max(1, 4096 // max(len(queries) * n_sims, 1))
    d_i, d_j = [], []
    for lo in range(0, n_prior, chunk):
        a, b = simulated_dissimilarity(spec, thetas[lo : lo + chunk], queries, n_sims, rng)
        d_i.append(a)
        d_j.append(b)
    sign = 2.0 * np.asarray(y) - 1.0
    log_w = special.log_ndtr(sign * (np.concatenate(d_j) - np.concatenate(d_i)) / sigma_r).sum(1)
    weights = np.exp(log_softmax(log_w, np))
    return WeightedSample(thetas, weights)


def compare_with_reference(samples: FloatArray, reference: WeightedSample) -> dict[str, float]:
    """How far a posterior sample is from the reference, per coordinate of θ.

    Returns the largest |mean − reference mean| in reference standard deviations, the range
    of the ratio sd / reference sd, and the reference's effective sample size.
    """
    z = np.abs(samples.mean(axis=0) - reference.mean) / reference.sd
    ratio = samples.std(axis=0) / reference.sd
    return {
        "max_abs_mean_z": float(z.max()),
        "sd_ratio_min": float(ratio.min()),
        "sd_ratio_max": float(ratio.max()),
        "reference_ess": reference.ess,
    }


__all__ = ["WeightedSample", "compare_with_reference", "reference_posterior"]
