"""The automated expert of ch. 6 (sec. 6.4.1): answers queries by the response model.

The :class:`AutomatedExpert` knows a target controller (the domain's reference controller)
and answers by the model's own response distribution,
y ~ Bernoulli(Φ((d(ξ_j) − d(ξ_i))/σ_r)), with d estimated from its own trajectories.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bayesrl.envs.rollout import controller_from
from bayesrl.inference.preference_bank import kernel_arrays
from bayesrl.models.preference import (
    SIGMA_R,
    TrajectoryPreferenceQuery,
    response_probability,
    trajectory_distance,
)
from bayesrl.policies.preference.domains import PreferenceDomain
from bayesrl.utils import check_positive, check_positive_int


@dataclass(frozen=True)
class AutomatedExpert:
    """An expert that knows a target controller and answers by the response model.

    d(ξ, θ*) is the mean trajectory distance f(ξ, ξ*) over ``n_sims`` K-step trajectories ξ*
    of the target from the query's start state; the answer is y = 1 (ξ_i preferred) with
    probability Φ((d(ξ_j) − d(ξ_i))/σ_r), sec. 6.2.1.
    """

    domain: PreferenceDomain
    sigma_r: float = SIGMA_R
    n_sims: int = 8

    def __post_init__(self) -> None:
        check_positive("sigma_r", self.sigma_r)
        check_positive_int("n_sims", self.n_sims)

    def dissimilarity(
        self, query: TrajectoryPreferenceQuery, rng: np.random.Generator
    ) -> tuple[float, float]:
        """(d(ξ_i, θ*), d(ξ_j, θ*)) from ``n_sims`` target trajectories."""
        starts = np.repeat(query.start[None], self.n_sims, axis=0)
        traj = controller_from(self.domain.core, self.domain.target, starts, query.K, rng)
        obs, act = kernel_arrays(traj, self.domain.action_table)
        d_i = trajectory_distance(query.obs_i, query.act_i, obs, act, self.domain.kernel)
        d_j = trajectory_distance(query.obs_j, query.act_j, obs, act, self.domain.kernel)
        return float(d_i.mean()), float(d_j.mean())

    def preference_probability(
        self, query: TrajectoryPreferenceQuery, rng: np.random.Generator
    ) -> float:
        """P(y = 1) = Φ(f*/σ_r) with f* = d(ξ_j) − d(ξ_i)."""
        d_i, d_j = self.dissimilarity(query, rng)
        return float(response_probability(d_j - d_i, self.sigma_r))

    def answer(self, query: TrajectoryPreferenceQuery, rng: np.random.Generator) -> int:
        """A stochastic response: 1 if ξ_i is preferred."""
        return int(rng.random() < self.preference_probability(query, rng))
