"""The exact within-task posteriors of ch. 3 (alg. 5) against direct algebra and enumeration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from bayesrl.inference.mdp_mixture import Hierarchy
from bayesrl.inference.task_posterior import TaskPosterior
from bayesrl.models.mdp_mixture import ClassPrior


def _prior(dim: int, goal: bool = False, size: int = 5) -> ClassPrior:
    prior = ClassPrior.from_niw(dim, mean_loc=-0.5, kappa=0.1, iw_scale=0.02, iw_dof=3.0)
    if not goal:
        return prior
    return prior.concat(
        ClassPrior(np.full(2, 2.0), np.full(2, 1.5), np.full(2, 3.0), np.full(2, 2.0))
    )


def _hierarchy(dim: int, goal: bool = False, aux: int = 2) -> Hierarchy:
    rng = np.random.default_rng(7)
    d = dim + (2 if goal else 0)
    means = rng.normal(-0.5, 0.3, size=(3, d))
    variances = rng.uniform(0.01, 0.05, size=(3, d))
    if goal:
        means[:, -2:] = [[0.5, 4.0], [3.5, 3.5], [4.0, 0.5]]
        variances[:, -2:] = 0.8
    return Hierarchy(
        means,
        variances,
        np.array([5.0, 2.0, 1.0]),
        alpha=1.5,
        prior=_prior(dim, goal),
        aux_classes=aux,
        new_class="auxiliary",  # alg. 5's m draws: the algebra below counts them
    )


def test_class_and_weight_posteriors_against_direct_gaussian_algebra() -> None:
    dim, sigma, n = 4, 0.3, 7
    post = TaskPosterior(_hierarchy(dim), sigma, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    q = rng.integers(0, 2, size=(n, dim)).astype(float)
    r = rng.normal(-1.0, 1.0, size=n)
    post.observe(q[:3], r[:3])
    post.observe(q[3:], r[3:])
    # Brute force: r ~ N(Q mu_c, Q S_c Q^T + sigma^2 I) for each candidate class.
    weights = np.array([5.0, 2.0, 1.0, 0.75, 0.75]) / (8.0 + 1.5)  # eq. 3.1 / alg. 5
    np.testing.assert_allclose(np.exp(post.log_weight), weights)
    logml = np.array(
        [
            stats.multivariate_normal(q @ m, q @ np.diag(v) @ q.T + sigma**2 * np.eye(n)).logpdf(r)
            for m, v in zip(post.means, post.variances, strict=True)
        ]
    )
    np.testing.assert_allclose(post.log_marginal_likelihood(), logml, rtol=1e-10)
    expected = weights * np.exp(logml - logml.max())
    np.testing.assert_allclose(post.class_probabilities(), expected / expected.sum(), rtol=1e-9)
    # Conditioning the joint Gaussian of (w, r) on r.
    for c in range(post.n_candidates):
        m, s = post.means[c], np.diag(post.variances[c])
        gain = s @ q.T @ np.linalg.inv(q @ s @ q.T + sigma**2 * np.eye(n))
        mean, cov = post.weight_posterior(c)
        np.testing.assert_allclose(mean, m + gain @ (r - q @ m), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(cov, s - gain @ q @ s, rtol=1e-8, atol=1e-12)
    draws = np.array([post.sample_weights(1, rng) for _ in range(4000)])
    mean, cov = post.weight_posterior(1)
    np.testing.assert_allclose(draws.mean(0), mean, atol=4 * np.sqrt(cov.diagonal().max() / 4000))


def test_goal_and_class_posterior_against_enumeration() -> None:
    """Domain 2: enumerate (class, goal cell) jointly, given rewards and visited cells."""
    dim, size = 3, 5
    post = TaskPosterior(
        _hierarchy(dim, goal=True, aux=1),
        0.2,
        np.random.default_rng(3),
        size=size,
        start=0,
        goal_dims=True,
    )
    rng = np.random.default_rng(4)
    q = rng.integers(0, 2, size=(4, dim)).astype(float)
    visited = [1, 2, 6, 7]
    post.observe(q, rng.normal(-1, 0.5, size=4), visited)
    logml = post.log_marginal_likelihood()
    grid = np.array([[i // size, i % size] for i in range(size * size)], dtype=float)
    joint = np.zeros((post.n_candidates, size * size))
    all_means = np.concatenate([post.hierarchy.means[:, -2:], np.zeros((1, 2))])
    for c in range(post.n_candidates):
        # The goal prior of class c: its Gaussian at the cell centres, start excluded.
        assert post.goal_prior is not None
        g = post.goal_prior[c]
        if c < 3:
            dens = stats.multivariate_normal(
                all_means[c], np.diag(post.hierarchy.variances[c, -2:])
            )
            ref = dens.pdf(grid)
            ref[0] = 0
            np.testing.assert_allclose(g, ref / ref.sum(), rtol=1e-9)
        for cell in range(size * size):
            if cell in visited or cell == 0:
                continue
            joint[c, cell] = np.exp(post.log_weight[c] + logml[c] - logml.max()) * g[cell]
    joint /= joint.sum()
    np.testing.assert_allclose(post.class_probabilities(), joint.sum(1), rtol=1e-9)
    for c in range(post.n_candidates):
        np.testing.assert_allclose(post.goal_posterior(c), joint[c] / joint[c].sum(), rtol=1e-9)


def test_measurement_is_what_the_rewards_alone_say() -> None:
    """With one-hot features (QᵀQ diagonal) the measurement is exact: z_d is the mean reward
    of the steps with feature d, V_d = σ²/n_d; an unexcited feature carries no information
    (G0's mean, a variance 10⁶ times G0's)."""
    dim, sigma = 3, 0.2
    prior = _prior(dim)
    post = TaskPosterior(Hierarchy.uninformed(prior), sigma, np.random.default_rng(0))
    rng = np.random.default_rng(2)
    rewards = {0: rng.normal(-0.3, sigma, 5), 1: rng.normal(-0.9, sigma, 2)}
    for d, r in rewards.items():
        post.observe(np.tile(np.eye(dim)[d], (len(r), 1)), r)
    value, variance = post.measurement()
    np.testing.assert_allclose(value[:2], [rewards[0].mean(), rewards[1].mean()], rtol=1e-9)
    np.testing.assert_allclose(variance[:2], [sigma**2 / 5, sigma**2 / 2], rtol=1e-9)
    g0_var = Hierarchy.uninformed(prior).variances[0, 2]
    assert value[2] == prior.mean_loc[2] and variance[2] == pytest.approx(1e6 * g0_var)


def test_observe_rejects_bad_shapes() -> None:
    post = TaskPosterior(_hierarchy(3), 0.1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="features"):
        post.observe(np.zeros((2, 4)), np.zeros(2))
    with pytest.raises(ValueError, match="sigma"):
        TaskPosterior(_hierarchy(3), 0.0, np.random.default_rng(0))
