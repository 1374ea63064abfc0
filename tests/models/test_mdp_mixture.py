"""The DP mixture declaration: its conjugate special case against the analytic posterior."""

from __future__ import annotations

import arviz as az
import numpy as np
import pymc as pm
import pytensor.tensor as pt
import pytest
from scipy import integrate, stats

from bayesrl.models.mdp_mixture import (
    ClassPrior,
    build_mdp_mixture,
    collapsed_hazard_logp,
    concentration_posterior,
    diagonal_mixture_logp,
    measured_mixture_logp,
    stick_breaking,
)


def test_stick_breaking_weights() -> None:
    w = stick_breaking(np.full(3, np.log(2.0))).eval()  # v = 1/2 each
    np.testing.assert_allclose(w, [0.5, 0.25, 0.125, 0.125])
    far = stick_breaking(np.array([50.0, 1.0])).eval()  # 1 − v = e^−50 is not rounded to 0
    np.testing.assert_allclose(far[1:] / np.exp(-50.0), [1 - np.exp(-1.0), np.exp(-1.0)])


def test_collapsed_hazard_prior_and_concentration_posterior_against_quadrature() -> None:
    """α ~ Gamma(1.5, 0.7) integrated out of Π_k Exponential(t_k; α) numerically: the density
    of the hazards, and the conditional mean and variance of α given them."""
    t = np.array([0.2, 1.7, 0.05, 0.4])
    shape, rate = 1.5, 0.7

    def joint(a: float, power: int = 0) -> float:
        prior = stats.gamma(shape, scale=1 / rate).pdf(a)
        return float(a**power * prior * stats.expon(scale=1 / a).pdf(t).prod())

    evidence = integrate.quad(joint, 0, np.inf)[0]
    logp = collapsed_hazard_logp(pt.as_tensor(t), shape, rate).eval()
    assert logp == pytest.approx(np.log(evidence), rel=1e-7)
    post_shape, post_rate = concentration_posterior(t[None], shape, rate)
    mean = integrate.quad(joint, 0, np.inf, args=(1,))[0] / evidence
    second = integrate.quad(joint, 0, np.inf, args=(2,))[0] / evidence
    assert post_shape[0] / post_rate[0] == pytest.approx(mean, rel=1e-7)
    assert post_shape[0] / post_rate[0] ** 2 == pytest.approx(second - mean**2, rel=1e-6)


def test_model_density_is_the_collapsed_hazard_prior_plus_g0_plus_the_mixture() -> None:
    """The marginal model's joint log density at a point, term by term with scipy."""
    prior = ClassPrior.from_niw(2, mean_loc=0.0, kappa=1.0, iw_scale=1.0, iw_dof=3.0)
    y = np.array([[0.1, -0.2], [1.0, 2.0], [0.3, 0.3]])
    model = build_mdp_mixture(y, prior, truncation=3)
    t = np.array([0.9, 0.35])
    v = -np.expm1(-t)
    mean = np.array([[0.0, 0.1], [1.0, 1.5], [-0.5, 0.2]])
    var = np.array([[0.5, 0.4], [0.8, 1.2], [0.3, 0.9]])
    point = {
        "stick_hazard_log__": np.log(t),
        "class_mean": mean,
        "class_var_log__": np.log(var),
    }
    logp = model.compile_logp(jacobian=False)(point)
    weights = np.array([v[0], (1 - v[0]) * v[1], (1 - v[0]) * (1 - v[1])])
    mixture = np.log(
        sum(
            weights[k] * stats.multivariate_normal(mean[k], np.diag(var[k])).pdf(y)
            for k in range(3)
        )
    ).sum()
    g0 = (
        stats.norm(prior.mean_loc, prior.mean_scale).logpdf(mean).sum()
        + stats.invgamma(prior.var_shape, scale=prior.var_rate).logpdf(var).sum()
    )
    sticks = collapsed_hazard_logp(pt.as_tensor(t), prior.alpha_shape, prior.alpha_rate).eval()
    assert logp == pytest.approx(mixture + g0 + sticks)


def test_mixture_logp_against_scipy() -> None:
    rng = np.random.default_rng(0)
    y = rng.normal(size=(5, 3))
    weights = np.array([0.2, 0.5, 0.3])
    mean = rng.normal(size=(3, 3))
    var = rng.uniform(0.5, 2.0, size=(3, 3))
    expected = np.log(
        sum(
            weights[k] * stats.multivariate_normal(mean[k], np.diag(var[k])).pdf(y)
            for k in range(3)
        )
    )
    np.testing.assert_allclose(diagonal_mixture_logp(y, weights, mean, var).eval(), expected)


def test_measured_mixture_logp_against_scipy() -> None:
    """Each task's measurement variance V_i adds to every class's variance; V = 0 is the
    plain mixture."""
    rng = np.random.default_rng(1)
    y = rng.normal(size=(4, 2))
    weights = np.array([0.6, 0.4])
    mean = rng.normal(size=(2, 2))
    var = rng.uniform(0.5, 2.0, size=(2, 2))
    noise = rng.uniform(0.0, 3.0, size=(4, 2))
    expected = np.log(
        [
            sum(
                weights[k]
                * stats.multivariate_normal(mean[k], np.diag(var[k] + noise[i])).pdf(y[i])
                for k in range(2)
            )
            for i in range(4)
        ]
    )
    np.testing.assert_allclose(measured_mixture_logp(y, weights, mean, var, noise).eval(), expected)
    np.testing.assert_allclose(
        measured_mixture_logp(y, weights, mean, var, np.zeros_like(noise)).eval(),
        diagonal_mixture_logp(y, weights, mean, var).eval(),
    )


@pytest.mark.parametrize("assignments", ["marginal", "explicit"])
def test_measurement_error_model_density(assignments: str) -> None:
    """The declared model with ``estimate_var``: the observed term is the measured mixture
    (marginal) or N(μ_c, σ²_c + V_i) at the assignments (explicit)."""
    prior = ClassPrior.from_niw(2, mean_loc=0.0, kappa=1.0, iw_scale=1.0, iw_dof=3.0)
    y = np.array([[0.1, -0.2], [1.0, 2.0], [0.3, 0.3]])
    noise = np.array([[0.0, 0.5], [2.0, 0.1], [10.0, 10.0]])
    model = build_mdp_mixture(y, prior, 3, assignments, estimate_var=noise)  # type: ignore[arg-type]
    point = model.initial_point()
    point["class_mean"] = np.array([[0.0, 0.1], [1.0, 1.5], [-0.5, 0.2]])
    var = np.exp(point["class_var_log__"])
    logp = model.compile_logp(vars=model.observed_RVs)(point)
    if assignments == "explicit":
        c = np.array([0, 2, 1])
        point["assignment"] = c
        logp = model.compile_logp(vars=model.observed_RVs)(point)
        expected = sum(
            stats.norm(point["class_mean"][c[i]], np.sqrt(var[c[i]] + noise[i])).logpdf(y[i]).sum()
            for i in range(3)
        )
    else:
        t = np.exp(point["stick_hazard_log__"])
        weights = stick_breaking(t).eval()
        expected = measured_mixture_logp(y, weights, point["class_mean"], var, noise).eval().sum()
    assert logp == pytest.approx(expected)


def test_explicit_model_logp_against_scipy() -> None:
    prior = ClassPrior.from_niw(2, mean_loc=0.0, kappa=1.0, iw_scale=1.0, iw_dof=3.0)
    y = np.array([[0.1, -0.2], [1.0, 2.0], [0.3, 0.3]])
    model = build_mdp_mixture(y, prior, truncation=3, assignments="explicit")
    assert {v.name for v in model.free_RVs} == {
        "stick_hazard",
        "class_mean",
        "class_var",
        "assignment",
    }
    point = model.initial_point()
    point["assignment"] = np.array([0, 2, 0])
    logp = model.compile_logp(vars=model.observed_RVs)(point)
    mean = np.zeros((3, 2))  # the initial point: G0's means, variances at their moments
    var = np.exp(point["class_var_log__"])
    expected = sum(
        stats.norm(mean[c], np.sqrt(var[c])).logpdf(y[i]).sum() for i, c in enumerate([0, 2, 0])
    )
    assert logp == pytest.approx(expected)


def test_every_variable_has_dims() -> None:
    prior = ClassPrior.from_niw(2, mean_loc=0.0, kappa=1.0, iw_scale=1.0, iw_dof=3.0)
    for assignments in ("marginal", "explicit"):
        model = build_mdp_mixture(np.zeros((4, 2)), prior, 3, assignments)  # type: ignore[arg-type]
        named = [v for v in model.named_vars if v != "stick_prior"]  # a scalar potential
        assert all(model.named_vars_to_dims.get(v) for v in named), model.named_vars_to_dims


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"estimates": np.zeros((3, 5))}, "estimates"),
        ({"truncation": 1}, "truncation"),
        ({"assignments": "collapsed"}, "assignments"),
        ({"estimate_var": np.ones((2, 2))}, "estimate_var must have the estimates' shape"),
        ({"estimate_var": -np.ones((3, 2))}, "finite and non-negative"),
    ],
)
def test_bad_inputs(kwargs: dict, match: str) -> None:
    prior = ClassPrior.from_niw(2, mean_loc=0.0, kappa=1.0, iw_scale=1.0, iw_dof=3.0)
    args = {"estimates": np.zeros((3, 2)), "prior": prior, **kwargs}
    with pytest.raises(ValueError, match=match):
        build_mdp_mixture(**args)


def test_bad_prior() -> None:
    with pytest.raises(ValueError, match="mean_scale"):
        ClassPrior(np.zeros(2), np.array([1.0, -1.0]), np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="iw_dof"):
        ClassPrior.from_niw(2, 0.0, 1.0, 1.0, iw_dof=0.5)


def test_conjugate_case_recovers_the_analytic_posterior() -> None:
    """One class (the first stick is 1), known variances: μ | M̂ is Normal in closed form.

    Sampler-fixture style (PyMC's ``tests/sampler_fixtures.py``): posterior moments, a KS
    test of the draws against the exact marginal, R-hat and ESS of two chains.
    """
    rng = np.random.default_rng(3)
    dim, n = 2, 6
    prior = ClassPrior.from_niw(dim, mean_loc=-0.5, kappa=0.5, iw_scale=0.5, iw_dof=3.0)
    known_var = np.array([0.3, 0.1])
    y = rng.normal([-1.0, 0.2], np.sqrt(known_var), size=(n, dim))
    model = build_mdp_mixture(y, prior, truncation=2)
    # The first stick's hazard at 30 (v = 1 − e^−30), not ∞: the second class's weight
    # e^−30 moves the density by about 1e-13.
    conjugate = pm.do(
        model, {"stick_hazard": np.array([30.0]), "class_var": np.tile(known_var, (2, 1))}
    )
    with conjugate:
        idata = pm.sample(
            draws=600,
            tune=300,
            chains=2,
            cores=1,
            random_seed=9,
            progressbar=False,
            compute_convergence_checks=False,
        )
    prior_prec = 1.0 / prior.mean_scale**2
    post_var = 1.0 / (prior_prec + n / known_var)
    post_mean = post_var * (prior_prec * prior.mean_loc + y.sum(0) / known_var)
    draws = idata.posterior["class_mean"].sel({"class": 0}).values.reshape(-1, dim)
    assert np.all(np.abs(draws.mean(0) - post_mean) < 4 * np.sqrt(post_var / 300))
    np.testing.assert_allclose(draws.var(0), post_var, rtol=0.15)
    # Level 0.001: the draws are near-independent (ESS ≈ 1100–1460 of 1200 over seeds 9–14),
    # so a correct sampler fails at 0.01 one seed in fifty (p = 0.0026 at seed 9 with
    # PyMC 5.28); a sampler off by a fifth of a posterior sd still fails at 0.001.
    for d in range(dim):
        ks = stats.kstest(draws[::2, d], stats.norm(post_mean[d], np.sqrt(post_var[d])).cdf)
        assert ks.pvalue > 0.001
    occupied = idata.posterior[["class_mean"]].sel({"class": 0})
    assert float(az.rhat(occupied)["class_mean"].max()) < 1.01
    assert float(az.ess(occupied)["class_mean"].min()) > 300
