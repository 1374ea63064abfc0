"""Query selection (Random, QBD, EBC), the automated expert, P̂0 and the BoTorch peer."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import special, stats

from bayesrl.envs.bicycle import BicycleCore
from bayesrl.envs.rollout import rollout_from
from bayesrl.inference.preference import PreferencePosterior, SamplerSettings
from bayesrl.models.preference import TrajectoryPreferenceQuery, trajectory_distance
from bayesrl.policies.preference.domains import DOMAINS, make_domain
from bayesrl.policies.preference.expert import AutomatedExpert
from bayesrl.policies.preference.learning import pairwise_gp_learning
from bayesrl.policies.preference.queries import (
    QuerySettings,
    ebc_query,
    expected_belief_change,
    qbd_query,
    qbd_threshold,
    random_query,
)
from tests.inference.test_preference import line_domain


def grid_problem(rng: np.random.Generator, g: int = 40, c: int = 6) -> dict[str, np.ndarray]:
    """A discrete grid of θ with a prior, a data likelihood and C candidates' P(y=1 | θ)."""
    prior = rng.dirichlet(np.ones(g))
    log_lik = rng.normal(0, 2, g)
    p1 = special.expit(rng.normal(0, 2, (g, c)))
    return {"prior": prior, "log_lik": log_lik, "p1": p1}


def brute_force_ebc(prior: np.ndarray, log_lik: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Σ_y P(y|D) Σ_θ |P(θ|D) − P(θ|D ∪ y)| by enumeration of the grid."""
    post = prior * np.exp(log_lik)
    post /= post.sum()
    h = np.zeros(p1.shape[1])
    for c in range(p1.shape[1]):
        for py in (p1[:, c], 1.0 - p1[:, c]):
            new = post * py / (post * py).sum()
            h[c] += (post * py).sum() * np.abs(post - new).sum()
    return h


def test_ebc_equals_brute_force_on_a_grid_with_exact_weights() -> None:
    p = grid_problem(np.random.default_rng(0))
    post = p["prior"] * np.exp(p["log_lik"])
    post /= post.sum()
    exact = brute_force_ebc(p["prior"], p["log_lik"], p["p1"])
    est = expected_belief_change(
        p["p1"], p["p1"], p["log_lik"], post_weights=post, prior_weights=p["prior"]
    )
    np.testing.assert_allclose(est, exact, rtol=1e-12)
    assert exact.max() - exact.min() > 0.05  # candidates differ: the ranking is meaningful


def test_ebc_monte_carlo_estimate_converges_to_brute_force() -> None:
    rng = np.random.default_rng(1)
    p = grid_problem(rng)
    post = p["prior"] * np.exp(p["log_lik"])
    post /= post.sum()
    exact = brute_force_ebc(p["prior"], p["log_lik"], p["p1"])
    s = rng.choice(len(post), 40_000, p=post)  # posterior sample S
    s0 = rng.choice(len(post), 40_000, p=p["prior"])  # prior sample S0
    est = expected_belief_change(p["p1"][s], p["p1"][s0], p["log_lik"][s0])
    np.testing.assert_allclose(est, exact, rtol=0.03)
    assert np.argmax(est) == np.argmax(exact)


def test_ebc_predictive_ratio_equals_brute_force_on_a_grid_with_exact_weights() -> None:
    # P(D)/P(D ∪ y) = 1 / P(y | D): with the exact posterior weights no prior draw is needed.
    for seed in (0, 5, 9):
        p = grid_problem(np.random.default_rng(seed))
        post = p["prior"] * np.exp(p["log_lik"])
        post /= post.sum()
        exact = brute_force_ebc(p["prior"], p["log_lik"], p["p1"])
        np.testing.assert_allclose(
            expected_belief_change(p["p1"], post_weights=post), exact, rtol=1e-12
        )
    with pytest.raises(ValueError, match="together"):
        expected_belief_change(p["p1"], p["p1"])


def test_ebc_predictive_ratio_stays_accurate_where_prior_draws_collapse() -> None:
    # A posterior concentrated on a few of 5000 grid points, as after many answers: 128 prior
    # draws rarely hit its mass, so their likelihood weights rest on one or two draws; the
    # predictive ratio needs only the posterior sample.
    rng = np.random.default_rng(6)
    g, c = 5000, 8
    prior = np.full(g, 1.0 / g)
    log_lik = rng.normal(0, 6, g)
    p1 = special.expit(rng.normal(0, 2, (g, c)))
    post = prior * np.exp(log_lik - log_lik.max())
    post /= post.sum()
    exact = brute_force_ebc(prior, log_lik, p1)
    err_prior, err_pred = [], []
    for _ in range(50):
        s = rng.choice(g, 64, p=post)
        s0 = rng.choice(g, 128, p=prior)
        est_prior = expected_belief_change(p1[s], p1[s0], log_lik[s0])
        est_pred = expected_belief_change(p1[s])
        err_prior.append(np.abs(est_prior - exact).mean() / exact.mean())
        err_pred.append(np.abs(est_pred - exact).mean() / exact.mean())
    assert np.mean(err_pred) < 0.15
    assert np.mean(err_prior) > 2 * np.mean(err_pred)


def test_ebc_query_with_the_predictive_ratio_draws_no_prior_policy() -> None:
    # A posterior of two opposite near-deterministic policies, half each: a candidate showing
    # one of each splits the posterior's answers (H near 2 · 0.5), one showing the same policy
    # twice leaves every answer at 1/2 (H = 0). No prior draw is simulated.
    domain = line_domain(K=4)
    rng = np.random.default_rng(11)
    posterior = PreferencePosterior(domain.bank_spec, rng=rng)
    left, right = [0.0, 50.0, 0, -50.0], [0.0, -50.0, 0, 50.0]
    posterior.samples = np.array([left, right] * 16)

    def refuse(n: int) -> np.ndarray:
        raise AssertionError("the predictive ratio needs no prior draws")

    posterior.prior_draws = refuse  # type: ignore[method-assign]
    settings = QuerySettings(ebc_ratio="predictive", n_candidates=6, ebc_posterior=32)
    query, info = ebc_query(domain, posterior, settings, rng)
    assert set(info) == {"ebc"}
    assert info["ebc"] > 0.8
    assert np.abs(query.act_i - query.act_j).max() > 0  # it shows the two policies apart
    with pytest.raises(ValueError, match="ebc_ratio"):
        QuerySettings(ebc_ratio="posterior").validate()  # type: ignore[arg-type]


def test_qbd_threshold_is_the_95_percent_point() -> None:
    for sigma_r in (0.5, 1.0, 3.0):
        t = qbd_threshold(sigma_r)
        assert stats.norm.cdf(t / sigma_r) == pytest.approx(0.95, abs=1e-12)
    with pytest.raises(ValueError, match="level"):
        qbd_threshold(1.0, 1.5)


def test_qbd_takes_the_first_disagreeing_pair_and_falls_back_to_the_most() -> None:
    domain = line_domain(K=4)
    rng = np.random.default_rng(2)
    posterior = PreferencePosterior(domain.bank_spec, rng=rng)
    settings = QuerySettings(qbd_tries=7)
    # Always-left against always-right: every pair of distinct draws disagrees (g ≥ 8 > t).
    posterior.samples = np.array([[0.0, 50.0, 0, -50.0], [0.0, -50.0, 0, 50.0]])
    _, info = qbd_query(domain, posterior, settings, rng)
    assert info["tries"] == 1 and info["disagreement"] > qbd_threshold(1.0)
    # Identical deterministic draws never disagree: all tries fail, the best (g = 0) is used.
    posterior.samples = np.array([[0.0, -50.0, 0, 50.0]] * 2)
    query, info = qbd_query(domain, posterior, settings, rng)
    assert info["tries"] == 7 and info["disagreement"] == 0.0
    np.testing.assert_allclose(query.obs_i, query.obs_j)


def test_random_query_uses_prior_policies_from_one_start() -> None:
    domain = line_domain(K=5)
    rng = np.random.default_rng(3)
    posterior = PreferencePosterior(domain.bank_spec, rng=rng)
    posterior.samples = np.zeros((4, 4))  # a posterior Random must ignore
    query, _ = random_query(domain, posterior, QuerySettings(), rng)
    assert query.K == 5
    np.testing.assert_allclose(query.obs_i[0], query.start)
    np.testing.assert_allclose(query.obs_j[0], query.start)


def test_expert_response_frequencies_match_the_probit_model() -> None:
    domain = line_domain(K=4, deterministic_target=True)
    rng = np.random.default_rng(4)
    start = np.array([[0.6]])
    traj = rollout_from(
        domain.core,
        domain.policy,
        np.array([[0, 0, 0, 0.0], [0, 0, 0, 0.0]]),
        np.repeat(start, 2, 0),
        4,
        rng,
    )
    obs, act = traj.observations, np.where(traj.actions[..., None] == 1, 1.0, -1.0)
    query = TrajectoryPreferenceQuery(start[0], obs[0], act[0], obs[1], act[1])
    # The target moves left from 0.6 for three steps, then right: one trajectory by hand.
    target_obs = np.array([[0.6], [0.35], [0.1], [-0.15], [0.1]])
    target_act = np.array([[-1.0], [-1.0], [-1.0], [1.0]])
    d_i = trajectory_distance(query.obs_i, query.act_i, target_obs, target_act)
    d_j = trajectory_distance(query.obs_j, query.act_j, target_obs, target_act)
    for sigma_r in (2.0, 6.0):
        expert = AutomatedExpert(domain, sigma_r=sigma_r, n_sims=1)
        p = stats.norm.cdf((d_j - d_i) / sigma_r)
        assert expert.preference_probability(query, rng) == pytest.approx(p, rel=1e-12)
        n = 1500
        freq = np.mean([expert.answer(query, rng) for _ in range(n)])
        assert abs(freq - p) < 4 * np.sqrt(p * (1 - p) / n)
    assert 0.05 < p < 0.95  # a response that is genuinely random


def test_domains_and_bicycle_start_states() -> None:
    assert set(DOMAINS) == {"mountain-car", "acrobot", "cartpole", "bicycle"}
    for name, (_, task) in DOMAINS.items():
        domain = make_domain(name)
        assert domain.K == task.K
        assert domain.action_table.shape[0] == domain.policy.n_actions
    assert make_domain("cartpole").policy.dim == 12
    assert make_domain("bicycle").policy.dim == 100
    starts = BicycleCore().query_starts(200, np.random.default_rng(5))
    assert np.abs(starts[:, 0]).max() <= 0.1 * np.pi / 15
    with pytest.raises(ValueError, match="unknown domain"):
        make_domain("maze")
    with pytest.raises(ValueError, match="K"):
        make_domain("acrobot", K=-3)


def test_pairwise_gp_peer_recommends_a_compared_policy() -> None:
    domain = line_domain(K=4, deterministic_target=True)
    settings = QuerySettings(n_candidates=8, sampler=SamplerSettings(draws=10, tune=10))
    checkpoints = list(pairwise_gp_learning(domain, settings, 3, np.random.default_rng(6)))
    assert [c.n_queries for c in checkpoints] == list(range(4))
    final = checkpoints[-1].theta_map
    assert final.shape == (4,) and np.all(np.isfinite(final))
    assert all(c.theta_mean is None for c in checkpoints)


def test_bicycle_posterior_update_runs_with_a_finite_likelihood() -> None:
    # Thesis sec. 6.4.2 (K = 300 there; 120 here keeps it fast and still has falls): prior
    # policies drop the bike within ~50–130 steps, and the fallen states' features (θ̇² up to
    # ~270) once made the PyTensor log-density NaN and SMC's tempering weights with it.
    rng = np.random.default_rng(7)
    domain = make_domain("bicycle", K=120)
    settings = QuerySettings(sampler=SamplerSettings(draws=48, chains=2, bank_size=6))
    posterior = PreferencePosterior(domain.bank_spec, settings=settings.sampler, rng=rng)
    expert = AutomatedExpert(domain, n_sims=2)
    queries = [random_query(domain, posterior, settings, rng)[0] for _ in range(2)]
    fallen = [abs(o[-1, 0]) > np.pi / 15 for q in queries for o in (q.obs_i, q.obs_j)]
    assert any(fallen)  # a fall inside the queries: the case the test is about
    y = np.array([expert.answer(q, rng) for q in queries])
    prior = posterior.samples.copy()
    diag = posterior.update(queries, y)
    assert posterior.samples.shape == (96, 100)
    assert np.all(np.isfinite(posterior.energy)) and np.isfinite(diag.r_hat_max)
    ll_post = posterior.log_likelihood(posterior.samples).sum(axis=1)
    ll_prior = posterior.log_likelihood(prior).sum(axis=1)
    assert np.all(np.isfinite(ll_prior)) and ll_prior.min() < -1e3  # the steep likelihood
    # The update moved the sample to where the answers are likely.
    assert np.median(ll_post) > np.median(ll_prior) + 100.0


def test_cartpole_preference_features_put_balancing_within_the_priors_reach() -> None:
    # A softmax policy whose logit contrast θ₂ − θ₀ (push right minus push left) lies along
    # the bang-bang target's gains, at norm 4: about the prior's typical ‖θ₂ − θ₀‖ (each entry
    # N(0, 2 + 2) over 4 features). On the failure-bound features (ch. 5's) it drops the pole
    # like a random policy (returns near −100); on the typical-box features of the ch. 6
    # variant it balances (returns near 0).
    import bayesrl.envs.cartpole as cp
    from bayesrl.policies.preference.domains import evaluate_policy

    domain = make_domain("cartpole")
    assert domain.core.feature_scale == "typical"
    obs = np.array([[0.6, -0.5, 0.05, 0.25]])
    np.testing.assert_allclose(domain.core.features(obs), [[0.5, -0.5, 0.5, 0.5]])
    gains = np.array([1.0, 2.0, 30.0, 5.0])
    returns = {}
    for scale in ("failure", "typical"):
        core = cp.CartPoleCore(action_mode="discrete", reward_mode="penalty", feature_scale=scale)
        d = dataclasses.replace(domain, core=core)
        direction = gains * cp.FEATURE_SCALES[scale]
        direction /= np.linalg.norm(direction)
        theta = np.zeros((3, 4))
        theta[2], theta[0] = 2.0 * direction, -2.0 * direction
        returns[scale] = evaluate_policy(d, theta.ravel(), 4, np.random.default_rng(1))
    assert returns["failure"] < -90
    assert returns["typical"] > -20


def test_cartpole_expert_answers_from_a_balancing_policy_inside_the_learners_class() -> None:
    """Cart-pole's target is θ* of the learner's softmax class (sec. 6.2's latent target),
    along the reference gains at contrast 8: it pushes under a leaning pole and balances
    (mean return above −10 over 1000 steps) where the prior's policies drop the pole
    (below −50)."""
    from bayesrl.envs.cartpole import REFERENCE_GAINS, TYPICAL_SCALE, target_along_gains
    from bayesrl.policies.preference.domains import random_policy_return, target_return

    theta = target_along_gains("typical", 8.0).reshape(3, 4)
    contrast = theta[2] - theta[0]
    assert np.linalg.norm(contrast) == pytest.approx(8.0)
    np.testing.assert_allclose(
        contrast / np.linalg.norm(contrast),
        REFERENCE_GAINS * TYPICAL_SCALE / np.linalg.norm(REFERENCE_GAINS * TYPICAL_SCALE),
    )
    assert np.all(theta[1] == 0.0)
    domain = make_domain("cartpole")
    obs = np.array([[0.0, 0.0, 0.05, 0.0], [0.0, 0.0, -0.05, 0.0]])  # leaning right, left
    actions = [domain.target(obs, np.random.default_rng(s)) for s in range(200)]
    right = np.mean([a[0] == 2 for a in actions]), np.mean([a[1] == 2 for a in actions])
    assert right[0] > 0.5 > right[1]  # pushes under the pole, like the reference
    expert = target_return(domain, 8, np.random.default_rng(0))
    prior = random_policy_return(domain, 16, np.random.default_rng(1))
    assert expert > -10.0 and prior < -50.0, (expert, prior)
