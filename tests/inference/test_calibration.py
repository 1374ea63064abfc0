"""Simulation-based calibration of the driver, the MDP class mixture and the preference model.

Every SBC here runs at fixed seeds, so its p-values are fixed numbers: the assertions are
deterministic. Each model's run is shared (module fixture) between the test that it is
calibrated and the test that a deliberately wrong sampler (the same posterior draws shifted by
one posterior standard deviation) is rejected by the same uniformity test.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from bayesrl.inference.calibration import (
    Simulations,
    mixture_fitter,
    mixture_simulator,
    preference_fitter,
    preference_simulator,
    rank_bins,
    rank_statistic,
    scaled,
    shifted,
    simulate_mixture,
    simulation_based_calibration,
    thin,
    uniformity,
)
from bayesrl.inference.mdp_mixture import MixtureFitter
from bayesrl.inference.preference import SamplerSettings
from bayesrl.models.mdp_mixture import ClassPrior
from bayesrl.models.policy import parametric_controller
from bayesrl.models.preference import PRIOR_SIGMA, TrajectoryPreferenceQuery
from bayesrl.policies.preference.expert import AutomatedExpert
from bayesrl.policies.preference.queries import paired_queries
from tests.inference.test_preference import line_domain

LEVEL = 0.01


# ------------------------------------------------------------------------------ the driver


def test_thin_keeps_evenly_spaced_draws_and_refuses_too_few() -> None:
    assert thin(np.arange(100), 5).tolist() == [0, 25, 50, 74, 99]
    with pytest.raises(ValueError, match="cannot thin 3 posterior draws to n_draws=4"):
        thin(np.arange(3), 4)


def test_ties_are_broken_uniformly() -> None:
    """A truth equal to half the draws of a 0/1 quantity: its rank spreads evenly over the
    ties, 5..15 out of 20 (a rank without the tie-break would always be 5)."""
    draws = np.repeat(np.array([0.0] * 5 + [1.0] * 10 + [2.0] * 5)[:, None], 11_000, axis=1)
    ranks = rank_statistic(np.ones(11_000), draws, np.random.default_rng(0))
    assert ranks.min() == 5 and ranks.max() == 15
    counts = np.bincount(ranks)[5:]
    assert counts.min() > 850 and counts.max() < 1150  # 1000 each


def test_rank_bins_split_ranks_evenly() -> None:
    assert np.bincount(rank_bins(19, 5)).tolist() == [4, 4, 4, 4, 4]
    assert np.bincount(rank_bins(10, 3)).tolist() == [4, 4, 3]
    with pytest.raises(ValueError, match="bins=12 exceeds the L \\+ 1 = 11 possible ranks"):
        rank_bins(10, 12)


def test_uniformity_refuses_ranks_out_of_range() -> None:
    with pytest.raises(ValueError, match="ranks must lie in \\[0, 9\\], got \\[0, 10\\]"):
        uniformity(np.array([[0], [10]]), 9)


def conjugate_normal(n_sims: int, seed: int = 0) -> Simulations:
    """μ ~ N(0, 1), y_1..5 ~ N(μ, 1): the exact posterior N(Σy/6, 1/6), sampled exactly."""

    def simulate(rng: np.random.Generator) -> tuple[dict[str, Any], Any]:
        mu = rng.standard_normal()
        return {"mu": mu}, mu + rng.standard_normal(5)

    def fit(y: Any, seed: int) -> dict[str, Any]:
        rng = np.random.default_rng(seed)
        return {"mu": y.sum() / 6 + rng.standard_normal(200) / np.sqrt(6)}

    return simulation_based_calibration(simulate, fit, n_sims, 49, seed)


def test_exact_posterior_is_calibrated_and_wrong_ones_are_not() -> None:
    """The driver on a known posterior: the exact sampler passes; shifted by 1 sd, over-
    (×1.5) and under- (×0.67) dispersed samplers fail, at 300 simulations."""
    sims = conjugate_normal(300)
    exact = uniformity(sims.ranks()["mu"], 49)
    assert exact.calibrated(LEVEL) and exact.n_sims == 300
    for wrong in (
        shifted(sims, ["mu"], 1.0),
        scaled(sims, ["mu"], 1.5),
        scaled(sims, ["mu"], 0.67),
    ):
        assert not uniformity(wrong.ranks()["mu"], 49).calibrated(1e-4)


def test_runs_are_reproducible_from_their_seed() -> None:
    a, b, c = conjugate_normal(5, seed=3), conjugate_normal(5, seed=3), conjugate_normal(5, seed=4)
    np.testing.assert_array_equal(a.draws["mu"], b.draws["mu"])
    assert not np.array_equal(a.truths["mu"], c.truths["mu"])


def test_a_fitter_missing_a_quantity_is_named() -> None:
    with pytest.raises(KeyError, match="no draws of 'mu'"):
        simulation_based_calibration(
            lambda rng: ({"mu": 0.0}, None), lambda data, seed: {"sigma": np.ones(10)}, 1, 5
        )


# ------------------------------------------------------------------ the MDP class mixture

MIXTURE_PRIOR = ClassPrior.from_niw(1, mean_loc=0.0, kappa=0.2, iw_scale=1.0, iw_dof=3.0)
MIXTURE_TASKS, MIXTURE_K, MIXTURE_L = 4, 3, 19


def test_mixture_simulator_draws_the_model_s_prior() -> None:
    """The occupied classes of 4 tasks under α ~ Gamma(1, 1), K = 3, against the exact
    prior probability 1 − E[Σ_k π_k⁴] of more than one class, from 1500 draws."""
    rng = np.random.default_rng(1)
    truths = [simulate_mixture(MIXTURE_PRIOR, 4, 3, rng)[0] for _ in range(1500)]
    occupied = np.array([t["occupied_classes"] for t in truths])
    # E over α of Σ_k π_k^4 for stick-breaking truncated at 3, by quadrature.
    from scipy import integrate

    def same_class(alpha: float) -> float:
        # E[v^4] and E[(1 − v)^4] for v ~ Beta(1, α).
        ev4 = 24 / ((1 + alpha) * (2 + alpha) * (3 + alpha) * (4 + alpha))
        e1v4 = alpha / (alpha + 4)
        return ev4 + e1v4 * ev4 + e1v4 * e1v4

    exact = integrate.quad(lambda a: np.exp(-a) * same_class(a), 0, np.inf)[0]
    assert abs(np.mean(occupied == 1) - exact) < 3 * np.sqrt(exact * (1 - exact) / 1500)
    pairs = np.array([t["coassigned"] for t in truths])
    assert pairs.shape == (1500, 6)
    np.testing.assert_array_equal(occupied == 1, pairs.all(axis=1))


@pytest.fixture(scope="module")
def mixture_sbc() -> Simulations:
    """8 simulations of 4 tasks in one dimension, K = 3, through ``MixtureFitter.fit`` at
    its default sampler (marginal NUTS, 2 chains) with 40 tune + 40 draws per chain.

    Each refit costs about 1.5 s (a quarter of it sampling: ``pm.sample`` rebuilds the
    model's logp graph and compiles the trace's point functions on every call) after one
    compilation of 10–15 s, so 8 simulations is what a test affords."""
    fitter = MixtureFitter(MIXTURE_PRIOR, truncation=MIXTURE_K, draws=40, tune=40)
    assert fitter.assignments == "marginal" and fitter.chains == 2
    return simulation_based_calibration(
        mixture_simulator(MIXTURE_PRIOR, MIXTURE_TASKS, MIXTURE_K),
        mixture_fitter(fitter),
        n_sims=8,
        n_draws=MIXTURE_L,
        seed=2012,
    )


def test_mixture_posterior_is_calibrated(mixture_sbc: Simulations) -> None:
    ranks = mixture_sbc.ranks()
    assert set(ranks) == {"alpha", "occupied_classes", "coassigned", "task_mean", "task_log_var"}
    assert ranks["coassigned"].shape == (8, 6) and ranks["task_mean"].shape == (8, 4)
    for name, r in ranks.items():
        result = uniformity(r, MIXTURE_L, bins=5)
        assert result.calibrated(LEVEL), (name, result.chi2_p_min, result.ks_p_min)


def test_measurement_error_mixture_posterior_is_calibrated() -> None:
    """SBC of the measurement-error model: the same 4 tasks and K = 3, each task's estimate
    drawn with a known variance V_i added to its class's (from none to 1000 E[σ²], the
    range of a weight a training task excited often, rarely, or never), fitted with
    ``estimate_var`` through the same ``MixtureFitter`` path."""
    noise = np.array([[0.0], [0.25], [1.0], [500.0]])
    simulate = mixture_simulator(MIXTURE_PRIOR, MIXTURE_TASKS, MIXTURE_K, estimate_var=noise)
    fitter = MixtureFitter(MIXTURE_PRIOR, truncation=MIXTURE_K, draws=40, tune=40)
    sims = simulation_based_calibration(
        simulate, mixture_fitter(fitter), n_sims=8, n_draws=MIXTURE_L, seed=2013
    )
    assert "estimate_var" in fitter.model.named_vars  # type: ignore[union-attr]
    for name, r in sims.ranks().items():
        result = uniformity(r, MIXTURE_L, bins=5)
        assert result.calibrated(LEVEL), (name, result.chi2_p_min, result.ks_p_min)
    # The negative control: the thesis's model, the same data taken as exact. The task
    # whose estimate is noisy looks like its own, wide class: the tasks' class
    # log-variances are biased (p ≈ 1e-5 here).
    plain = mixture_fitter(MixtureFitter(MIXTURE_PRIOR, truncation=MIXTURE_K, draws=40, tune=40))
    exact = simulation_based_calibration(
        simulate, lambda data, seed: plain(data[0], seed), 8, MIXTURE_L, seed=2013
    )
    result = uniformity(exact.ranks()["task_log_var"], MIXTURE_L, 5)
    assert not result.calibrated(LEVEL), (result.chi2_p_min, result.ks_p_min)
    with pytest.raises(ValueError, match=r"estimate_var must be n_tasks x D = \(4, 1\)"):
        mixture_simulator(MIXTURE_PRIOR, MIXTURE_TASKS, MIXTURE_K, estimate_var=noise[:2])


def test_mixture_sbc_rejects_a_sampler_off_by_one_posterior_sd(mixture_sbc: Simulations) -> None:
    """The per-task means shifted by one posterior sd fail (p ≈ 1e-5 at 8 simulations).

    α and the log-variances shifted alike are not rejected at this size (p ≈ 0.1 and 0.07):
    their posteriors are wide and skewed. ``benchmarks/bench_calibration.py`` shows them
    at 100 simulations.
    """
    result = uniformity(shifted(mixture_sbc, ["task_mean"]).ranks()["task_mean"], MIXTURE_L, 5)
    assert not result.calibrated(LEVEL), (result.chi2_p_min, result.ks_p_min)


# ------------------------------------------------------------------ the preference likelihood

PREFERENCE_L = 19


def line_sbc_problem(n_queries: int, expert_sims: int) -> tuple[Any, Any]:
    """The 4-parameter line domain of test_preference: random queries (two prior policies
    from a start of P̂0), answered by the automated expert whose target is π_θ*."""
    domain = line_domain()
    dim = domain.policy.dim

    def make_query(rng: np.random.Generator) -> TrajectoryPreferenceQuery:
        theta = PRIOR_SIGMA * rng.standard_normal((2, dim))
        return paired_queries(domain, domain.start_sampler(1, rng), theta[:1], theta[1:], rng)[0]

    def answer(theta: Any, query: TrajectoryPreferenceQuery, rng: np.random.Generator) -> int:
        target = parametric_controller(domain.policy, theta, domain.core)
        expert = AutomatedExpert(dataclasses.replace(domain, target=target), n_sims=expert_sims)
        return expert.answer(query, rng)

    return domain, preference_simulator(dim, make_query, answer, n_queries)


@pytest.fixture(scope="module")
def preference_sbc() -> Simulations:
    """24 simulations of 5 answered queries on the line, one update each through the default
    sampler (nutpie NUTS on the bank, 2 chains) at 100 tune + 100 draws per chain."""
    domain, simulate = line_sbc_problem(n_queries=5, expert_sims=64)
    settings = SamplerSettings(draws=100, tune=100)
    assert settings.sampler == "nutpie" and settings.chains == 2
    return simulation_based_calibration(
        simulate, preference_fitter(domain.bank_spec, settings), 24, PREFERENCE_L, seed=2012
    )


def test_preference_posterior_is_calibrated(preference_sbc: Simulations) -> None:
    ranks = preference_sbc.ranks()["theta"]
    assert ranks.shape == (24, 4)
    result = uniformity(ranks, PREFERENCE_L, bins=5)
    assert result.calibrated(LEVEL), (result.chi2_p, result.ks_p)


def test_preference_sbc_rejects_a_sampler_off_by_one_posterior_sd(
    preference_sbc: Simulations,
) -> None:
    result = uniformity(shifted(preference_sbc, ["theta"]).ranks()["theta"], PREFERENCE_L, bins=5)
    assert not result.calibrated(LEVEL), (result.chi2_p_min, result.ks_p_min)
