"""The exact within-task posteriors of ch. 3 given a fixed hierarchy (alg. 3 line 5; alg. 5).

Within a task (sec. 3.5) the hierarchy Ψ̂ fitted by :mod:`bayesrl.inference.mdp_mixture` is
fixed, so the posterior of the new task's class, of its colour weights w and (domain 2) of
its goal cell is exact and closed-form (:class:`TaskPosterior`): a Gaussian conjugate update
of w per class, the marginal likelihood of the rewards per class for the class weights of
eq. 3.1 with the new class (G0's predictive, or ``m`` auxiliary classes drawn from G0), and
the goal posterior as the class's discretised Gaussian with the visited cells removed. No
MCMC runs inside the agent's step loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import solve_triangular

from bayesrl.envs.colored_maze import discretised_goal_pmf
from bayesrl.inference.mdp_mixture import Hierarchy
from bayesrl.utils import FloatArray


@dataclass
class TaskPosterior:
    """The exact posterior of a new task given a fixed hierarchy Ψ̂ (sec. 3.5, alg. 5).

    The candidate classes are Ψ̂'s occupied classes with prior weight n_c / (N + α) (eq. 3.1)
    and the new class with weight α / (N + α): G0's predictive by default, or alg. 5's m
    auxiliary classes drawn from G0 (``Hierarchy.candidates``). Given
    rewards r_t = w·q_t + ε, ε ~ N(0, σ²), class c's w posterior is Gaussian with precision
    Λ_c = diag(1/σ²_c) + QᵀQ/σ² and mean Λ_c⁻¹(μ_c/σ²_c + Qᵀr/σ²); Pr(c | O) is proportional to
    the class weight times the marginal likelihood N(r; Qμ_c, QΣ_cQᵀ + σ²I), computed from the
    sufficient statistics (QᵀQ, Qᵀr, rᵀr, n). In domain 2 (``goal_dims``: the last two
    dimensions of the hierarchy are the goal's (row, col)), each class's goal prior is its
    discretised Gaussian; not having found the goal in the visited cells multiplies Pr(c | O)
    by 1 − P_c(visited) and removes the visited cells from the goal posterior.

    Args:
        hierarchy: Ψ̂.
        sigma: the known reward noise σ.
        rng: draws the auxiliary classes (``new_class="auxiliary"``).
        size, start: the grid (domain 2 only).
        goal_dims: whether the hierarchy's last two dimensions are the goal.
    """

    hierarchy: Hierarchy
    sigma: float
    rng: np.random.Generator
    size: int = 0
    start: int = 0
    goal_dims: bool = False
    log_weight: FloatArray = field(init=False)
    means: FloatArray = field(init=False)
    variances: FloatArray = field(init=False)
    goal_prior: FloatArray | None = field(init=False)

    def __post_init__(self) -> None:
        h = self.hierarchy
        if not self.sigma > 0:
            raise ValueError(f"sigma must be positive, got {self.sigma!r}")
        means, variances, self.log_weight = h.candidates(self.rng)
        w_dim = means.shape[1] - (2 if self.goal_dims else 0)
        self.means, self.variances = means[:, :w_dim], variances[:, :w_dim]
        self.goal_prior = None
        if self.goal_dims:
            if self.size < 2:
                raise ValueError(f"size must be the grid side (>= 2) in domain 2, got {self.size}")
            self.goal_prior = discretised_goal_pmf(
                self.size, means[:, w_dim:], variances[:, w_dim:], exclude=self.start
            )
            self.visited = np.zeros(self.size * self.size, dtype=bool)
            self.visited[self.start] = True
        self.gram = np.zeros((w_dim, w_dim))
        self.moment = np.zeros(w_dim)
        self.sum_sq = 0.0
        self.n = 0
        self._cache: tuple[FloatArray, FloatArray, FloatArray] | None = None

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    @property
    def n_candidates(self) -> int:
        return len(self.log_weight)

    def observe(self, features: FloatArray, rewards: FloatArray, cells: Any = None) -> None:
        """Add steps: q_t (``n x D``), r_t (``n``), and (domain 2) the cells entered."""
        q = np.atleast_2d(np.asarray(features, dtype=float))
        r = np.atleast_1d(np.asarray(rewards, dtype=float))
        if q.shape != (len(r), self.dim):
            raise ValueError(f"features must be {len(r)} x {self.dim}, got {q.shape}")
        self.gram += q.T @ q
        self.moment += q.T @ r
        self.sum_sq += float(r @ r)
        self.n += len(r)
        if cells is not None and self.goal_dims:
            self.visited[np.asarray(cells, dtype=np.int64)] = True
        self._cache = None

    def _conjugate(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per class: Cholesky factors of Λ_c, posterior means, log marginal likelihoods."""
        if self._cache is not None:
            return self._cache
        s2 = self.sigma**2
        prior_prec = 1.0 / self.variances
        prec = self.gram[None] / s2 + prior_prec[:, :, None] * np.eye(self.dim)
        chols = np.linalg.cholesky(prec)
        eta = prior_prec * self.means + self.moment[None] / s2
        post_means = np.linalg.solve(prec, eta[..., None])[..., 0]
        log_ml = (
            -0.5 * self.n * np.log(2 * np.pi * s2)
            - 0.5 * self.sum_sq / s2
            - 0.5 * np.sum(prior_prec * self.means**2, axis=1)
            + 0.5 * np.sum(eta * post_means, axis=1)
            + 0.5 * np.sum(np.log(prior_prec), axis=1)
            - np.sum(np.log(np.diagonal(chols, axis1=1, axis2=2)), axis=1)
        )
        cache = (np.asarray(chols), np.asarray(post_means), np.asarray(log_ml, dtype=float))
        self._cache = cache
        return cache

    def log_marginal_likelihood(self) -> FloatArray:
        """log p(r_1..r_n | class c) per candidate class (rewards only)."""
        return self._conjugate()[2].copy()

    def class_probabilities(self) -> FloatArray:
        """Pr(c | O): eq. 3.1/alg. 5 weights × reward marginal likelihood × goal evidence."""
        logits = self.log_weight + self._conjugate()[2]
        if self.goal_prior is not None:
            missed = 1.0 - self.goal_prior[:, self.visited].sum(axis=1)
            logits = logits + np.log(np.clip(missed, 1e-300, None))
        logits = logits - logits.max()
        p = np.exp(logits)
        return np.asarray(p / p.sum())

    def weight_posterior(self, c: int) -> tuple[FloatArray, FloatArray]:
        """Mean and covariance of w | class c, O."""
        chols, means, _ = self._conjugate()
        inv_chol = solve_triangular(chols[c], np.eye(self.dim), lower=True)
        return means[c].copy(), inv_chol.T @ inv_chol

    def goal_posterior(self, c: int) -> FloatArray:
        """Pr(goal = cell | class c, goal not in the visited cells): ``size²``."""
        if self.goal_prior is None:
            raise ValueError("goal_posterior needs goal_dims=True (domain 2)")
        p = np.where(self.visited, 0.0, self.goal_prior[c])
        total = p.sum()
        if total <= 0:  # every cell this class allows was visited: fall back to uniform
            p = (~self.visited).astype(float)
            total = p.sum()
        return np.asarray(p / total)

    def sample_weights(self, c: int, rng: np.random.Generator) -> FloatArray:
        """w ~ N(mean_c, Λ_c⁻¹) through Λ_c's Cholesky factor."""
        chols, means, _ = self._conjugate()
        z = rng.standard_normal(self.dim)
        return np.asarray(means[c] + solve_triangular(chols[c].T, z, lower=False))

    def choose_class(self, rng: np.random.Generator, rule: str = "sample") -> int:
        """A class for the next sampled MDP: drawn from Pr(c | O), or its mode (``"map"``)."""
        p = self.class_probabilities()
        if rule == "map":
            return int(np.argmax(p))
        if rule != "sample":
            raise ValueError(f"rule must be 'sample' or 'map', got {rule!r}")
        return int(rng.choice(len(p), p=p))

    def estimate(self) -> FloatArray:
        """M̂ for the hierarchy: w's posterior mean under the most probable class (sec. 3.5)."""
        c = int(np.argmax(self.class_probabilities()))
        return self._conjugate()[1][c].copy()

    def measurement(self, c: int = 0) -> tuple[FloatArray, FloatArray]:
        """What the rewards alone say about each weight: a value z_d and its variance V_d.

        The rewards' likelihood in w is Gaussian with precision QᵀQ/σ²; this is its diagonal
        summary, read from class ``c``'s posterior N(b, B) and prior N(μ, diag(s²)) by
        removing the prior per dimension: 1/V_d = 1/B_dd − 1/s²_d and
        z_d = V_d (b_d/B_dd − μ_d/s²_d). Exact when QᵀQ is diagonal (z_d is then the mean
        of the rewards of the steps that excite feature d, V_d = σ²/n_d); otherwise B_dd
        carries the correlations between the features in the marginal sense. A dimension the
        rewards leave (almost) unconstrained, 1/V_d below 10⁻⁶/s²_d, gets z_d = μ_d and
        V_d = 10⁶ s²_d: no information, without dividing by a rounding error.
        These are the data of the measurement-error hierarchy
        (:func:`~bayesrl.models.mdp_mixture.build_mdp_mixture` with ``estimate_var``), which
        needs what a task measured, not its posterior mean, which the prior has shrunk.
        """
        means, cov = self.weight_posterior(c)
        b, big_b = means, np.diagonal(cov)
        prior_var, prior_mean = self.variances[c], self.means[c]
        info = 1.0 / big_b - 1.0 / prior_var
        known = info * prior_var > 1e-6
        safe = np.where(known, info, 1.0)
        value = np.where(known, (b / big_b - prior_mean / prior_var) / safe, prior_mean)
        variance = np.where(known, 1.0 / safe, 1e6 * prior_var)
        return np.asarray(value), np.asarray(variance)
