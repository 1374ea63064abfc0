"""Ch. 3 fidelity: the new-class candidate is G0's predictive (sec. 3.5), and Ψ̂ is the draw
of highest density on the natural space."""

from __future__ import annotations

import arviz as az
import numpy as np
import pymc as pm

from bayesrl.inference.mdp_mixture import Hierarchy, hpd_draw, natural_log_density
from bayesrl.inference.task_posterior import TaskPosterior
from bayesrl.models.mdp_mixture import ClassPrior, build_mdp_mixture


def _prior(dim: int) -> ClassPrior:
    return ClassPrior(
        mean_loc=np.full(dim, -0.5),
        mean_scale=np.full(dim, 0.5),
        var_shape=np.full(dim, 3.0),
        var_rate=np.full(dim, 0.1),
    )


def _wrong(prior: ClassPrior, dim: int, **kwargs: object) -> Hierarchy:
    """Two confident classes far from the task below, 20 tasks between them."""
    return Hierarchy(
        means=np.stack([np.full(dim, 3.0), np.full(dim, -4.0)]),
        variances=np.full((2, dim), 1e-4),
        counts=np.array([12.0, 8.0]),
        alpha=1.5,
        prior=prior,
        **kwargs,  # type: ignore[arg-type]
    )


def test_the_default_new_class_is_g0s_predictive_with_the_whole_new_class_weight() -> None:
    dim = 4
    prior = _prior(dim)
    means, variances, log_weight = _wrong(prior, dim, aux_classes=3).candidates(
        np.random.default_rng(0)
    )
    g0 = Hierarchy.uninformed(prior)
    assert means.shape == (3, dim)
    np.testing.assert_allclose(means[2], g0.means[0])
    np.testing.assert_allclose(variances[2], g0.variances[0])
    np.testing.assert_allclose(np.exp(log_weight), np.array([12.0, 8.0, 1.5]) / 21.5)
    # Alg. 5's auxiliary draws remain an option: m narrow draws sharing alpha / (N + alpha).
    means, _, log_weight = _wrong(prior, dim, aux_classes=3, new_class="auxiliary").candidates(
        np.random.default_rng(0)
    )
    assert means.shape == (5, dim)
    np.testing.assert_allclose(np.exp(log_weight[2:]), 0.5 / 21.5)


def test_a_novel_task_gets_exactly_the_uninformed_posterior() -> None:
    """Sec. 3.5: "Otherwise, the agent performs no worse than if it used the prior G0". On a
    task unlike every known class the class posterior moves to the new class, whose w
    posterior is then the uninformed agent's — with alg. 5's fixed auxiliary draws it is
    not (their narrow variances keep w near where they happened to fall)."""
    dim, sigma = 4, 0.2
    prior = _prior(dim)
    rng = np.random.default_rng(1)
    w = rng.normal(-0.5, 0.6, size=dim)
    q = rng.integers(0, 2, size=(30, dim)).astype(float)
    r = q @ w + sigma * rng.standard_normal(30)
    posteriors = {
        rule: TaskPosterior(
            _wrong(prior, dim, aux_classes=3, new_class=rule), sigma, np.random.default_rng(2)
        )
        for rule in ("predictive", "auxiliary")
    }
    uninformed = TaskPosterior(Hierarchy.uninformed(prior), sigma, np.random.default_rng(2))
    for post in (*posteriors.values(), uninformed):
        post.observe(q, r)
    informed = posteriors["predictive"]
    assert informed.class_probabilities()[2] > 1 - 1e-6
    mean, cov = informed.weight_posterior(2)
    ref_mean, ref_cov = uninformed.weight_posterior(0)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-12)
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-12)
    aux = posteriors["auxiliary"]
    best = int(np.argmax(aux.class_probabilities()))
    assert not np.allclose(aux.weight_posterior(best)[0], ref_mean, atol=1e-3)


def _fake_posterior(model: pm.Model, draws: int, lp: np.ndarray) -> az.InferenceData:
    """Prior draws of the free variables standing in for a chain, with a given ``lp``."""
    names = ["stick_hazard", "class_mean", "class_var"]
    values = pm.draw([model[n] for n in names], draws=draws, random_seed=3)
    return az.from_dict(
        posterior={n: v[None] for n, v in zip(names, values, strict=True)},
        sample_stats={"lp": lp},
    )


def test_psi_hat_is_rescored_on_the_natural_space() -> None:
    rng = np.random.default_rng(4)
    estimates = rng.normal(size=(6, 2))
    model = build_mdp_mixture(estimates, _prior(2), truncation=4)
    lp = -np.arange(12.0)[None]  # a stale score ranking draw 0 first
    idata = _fake_posterior(model, 12, lp)
    natural = natural_log_density(idata, model)
    # Independently: the sampler's density with the Jacobians, minus the log transforms'
    # log-Jacobians log t (hazards) and log σ² (class variances).
    with_jacobian = model.compile_logp(jacobian=True)
    post = idata.posterior
    for i in range(12):
        t = post["stick_hazard"].values[0, i]
        v = post["class_var"].values[0, i]
        point = {
            "stick_hazard_log__": np.log(t),
            "class_mean": post["class_mean"].values[0, i],
            "class_var_log__": np.log(v),
        }
        expected = float(with_jacobian(point)) - np.log(t).sum() - np.log(v).sum()
        np.testing.assert_allclose(natural[i], expected, rtol=1e-10)
    assert hpd_draw(idata) == 0  # the stored lp
    assert hpd_draw(idata, model) == int(np.argmax(natural)) != 0


def test_natural_density_is_compiled_once_and_follows_the_models_data() -> None:
    """A fitter keeps its model and moves its shared data to more tasks at each refit; the
    density compiled on the first call must score the draws on the new data, as a fresh
    compile of the model's log p does."""
    import bayesrl.inference.mdp_mixture as mixture

    rng = np.random.default_rng(5)
    model = build_mdp_mixture(rng.normal(size=(6, 2)), _prior(2), truncation=4)
    idata = _fake_posterior(model, 5, np.zeros((1, 5)))
    before = natural_log_density(idata, model)
    compiled = mixture._NATURAL_LOGP[model]
    more = rng.normal(size=(9, 2))
    pm.set_data({"estimates": more}, model=model, coords={"task": np.arange(9)})
    after = natural_log_density(idata, model)
    assert mixture._NATURAL_LOGP[model] is compiled
    assert not np.allclose(before, after)  # the three new tasks count
    fresh = model.compile_logp(jacobian=False)
    post = idata.posterior
    for i in range(5):
        point = {
            "stick_hazard_log__": np.log(post["stick_hazard"].values[0, i]),
            "class_mean": post["class_mean"].values[0, i],
            "class_var_log__": np.log(post["class_var"].values[0, i]),
        }
        np.testing.assert_allclose(after[i], float(fresh(point)), rtol=1e-10)
