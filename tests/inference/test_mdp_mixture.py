"""Between-task fits of the MDP class mixture: summaries by hand, classes recovered."""

from __future__ import annotations

import arviz as az
import numpy as np
import pytest
import xarray as xr
from scipy import stats
from scipy.sparse.csgraph import connected_components
from scipy.special import polygamma

from bayesrl.inference import mdp_mixture
from bayesrl.inference.mdp_mixture import (
    Hierarchy,
    MixtureFitter,
    adjusted_rand_index,
    assignment_probabilities,
    class_weights,
    coassignment_matrix,
    convergence,
    hpd_draw,
    initial_partition,
    initial_scales,
    initial_values,
    label_invariant_draws,
    label_invariant_rhat,
    occupied_classes,
    posterior_mode,
)
from bayesrl.models.mdp_mixture import ClassPrior


def test_adjusted_rand_index_by_hand() -> None:
    assert adjusted_rand_index([0, 0, 1, 1], [1, 1, 0, 0]) == 1.0
    # Hubert & Arabie's example value for these partitions: 0.24242...
    assert adjusted_rand_index([0, 0, 0, 1, 1, 1], [0, 0, 1, 1, 2, 2]) == pytest.approx(
        0.242424, abs=1e-6
    )


def test_hpd_draw_and_summaries_on_a_hand_made_posterior() -> None:
    stick = np.array([[[0.5], [0.9], [0.2]]])  # 1 chain, 3 draws, K = 2
    idata = az.from_dict(
        posterior={
            "stick": stick,
            "class_mean": np.array([[[[0.0], [5.0]]] * 3]),
            "class_var": np.ones((1, 3, 2, 1)),
            "alpha": np.ones((1, 3)),
        },
        sample_stats={"lp": np.array([[-3.0, -1.0, -2.0]])},
    )
    assert hpd_draw(idata) == 1
    np.testing.assert_allclose(class_weights(idata)[:, 0], [0.5, 0.9, 0.2])
    y = np.array([[0.1], [4.9]])
    p = assignment_probabilities(idata, y)
    assert p.shape == (3, 2, 2)
    lik = stats.norm(0, 1).pdf(0.1), stats.norm(5, 1).pdf(0.1)
    np.testing.assert_allclose(p[0, 0, 0], 0.5 * lik[0] / (0.5 * lik[0] + 0.5 * lik[1]))
    co = coassignment_matrix(p)
    assert co[0, 1] < 1e-4 and co[0, 0] > 0.999
    assert posterior_mode(occupied_classes(p, np.random.default_rng(0))) == 2
    prior = ClassPrior.from_niw(1, mean_loc=-0.5, kappa=0.1, iw_scale=0.02, iw_dof=3.0)
    h = Hierarchy.from_draw(idata, y, 1, prior)
    assert h.n_classes == 2 and h.counts.tolist() == [1.0, 1.0]


def test_a_class_of_the_hierarchy_is_its_predictive_with_the_mean_integrated_out() -> None:
    """A new task's M̂ in class c given the draw's assignments and σ²_c: y_1..y_n, y_new are
    jointly Gaussian (mean m, covariance s²·11ᵀ + σ²I), so its predictive is that Gaussian
    conditioned on the class's estimates (computed here by conditioning, not by the
    conjugate update the code uses)."""
    class_var = np.array([[[[0.04, 0.09], [0.25, 0.01]]]])  # 1 chain, 1 draw, K=2, D=2
    idata = az.from_dict(
        posterior={
            "stick": np.array([[[0.5]]]),
            "class_mean": np.array([[[[-1.0, 0.5], [2.0, 3.0]]]]),
            "class_var": class_var,
            "alpha": np.ones((1, 1)),
        },
    )
    y = np.array([[-1.1, 0.4], [-0.8, 0.7], [-1.3, 0.55], [2.2, 3.05]])  # 3 tasks + 1
    prior = ClassPrior(
        mean_loc=np.array([0.0, 1.0]),
        mean_scale=np.array([1.5, 0.5]),
        var_shape=np.full(2, 3.0),
        var_rate=np.full(2, 0.1),
    )
    h = Hierarchy.from_draw(idata, y, 0, prior, class_params="predictive")
    assert h.counts.tolist() == [3.0, 1.0]
    for k, rows in ((0, y[:3]), (1, y[3:])):
        for d in range(2):
            m, s2, v = prior.mean_loc[d], prior.mean_scale[d] ** 2, class_var[0, 0, k, d]
            n = len(rows)
            cov = s2 * np.ones((n + 1, n + 1)) + v * np.eye(n + 1)
            gain = np.linalg.solve(cov[:n, :n], cov[:n, n])
            mean = m + gain @ (rows[:, d] - m)
            var = cov[n, n] - gain @ cov[:n, n]
            assert h.means[k, d] == pytest.approx(mean, rel=1e-10)
            assert h.variances[k, d] == pytest.approx(var, rel=1e-10)
            assert h.variances[k, d] > v  # wider than the plug-in by the mean's uncertainty
    plug = Hierarchy.from_draw(idata, y, 0, prior)  # the default: the thesis's plug-in
    np.testing.assert_array_equal(plug.means, [[-1.0, 0.5], [2.0, 3.0]])
    np.testing.assert_array_equal(plug.variances, class_var[0, 0])
    message = "class_params must be 'predictive', 'draw' or 'posterior', got 'x'"
    with pytest.raises(ValueError, match=message):
        Hierarchy.from_draw(idata, y, 0, prior, class_params="x")  # type: ignore[arg-type]


def _three_classes(per_class: int) -> tuple[np.ndarray, np.ndarray, ClassPrior]:
    """3 well-separated classes in 3 dimensions, ``per_class`` tasks each (seed 11)."""
    rng = np.random.default_rng(11)
    centres = np.array([[-1.0, -1.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])
    truth = np.repeat([0, 1, 2], per_class)
    y = centres[truth] + 0.1 * rng.standard_normal((len(truth), 3))
    prior = ClassPrior.from_niw(3, mean_loc=-0.5, kappa=0.02, iw_scale=0.02, iw_dof=3.0)
    return truth, y, prior


def _majority_partition(co: np.ndarray) -> np.ndarray:
    """Tasks linked where the posterior puts them together more often than not."""
    return connected_components(co > 0.5, directed=False)[1]


def test_initial_partition_cuts_well_separated_classes_at_the_truth() -> None:
    truth, y, prior = _three_classes(8)
    assert adjusted_rand_index(truth, initial_partition(y, prior, 6)) == 1.0


#: The wrong starts: every task in one class, and every task in its own class.
WRONG_STARTS = {
    "all_in_one": lambda estimates, prior, truncation: np.zeros(len(estimates), np.int64),
    "all_apart": lambda estimates, prior, truncation: np.arange(len(estimates)),
}


@pytest.mark.parametrize(
    ("assignments", "start"),
    [("marginal", "all_in_one"), ("marginal", "all_apart")],
)
def test_well_separated_classes_are_recovered_from_a_wrong_start(
    assignments: str, start: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """3 classes of 4 tasks, the chain started from a wrong partition (the fitter's start,
    ``initial_partition``, replaced): the sampler must find the true partition.

    Measured over seeds 1-5 (200 + 200 iterations, 12 tasks, K = 12): the majority
    co-assignment partition was the truth in all 15 runs, with Pr(same class) at least
    0.90 (marginal) and 0.77 (explicit) within classes and below 0.001 across them, and
    3 occupied classes the posterior mode. (The HPD draw's argmax split one class in 4 of
    the 15 runs, ARI 0.76-0.88, so it is not the summary tested here.) The explicit
    sampler does not reliably leave an all-in-one start (seeds 3, 4: still one class after
    1300 iterations), and on an AVX-512 machine it kept one class split from an all-apart
    start at seeds 4-6 of 1-6 (majority partition ARI 0.84), so both starts are tested with
    the marginal sampler, the default, only.
    """
    monkeypatch.setattr(mdp_mixture, "initial_partition", WRONG_STARTS[start])
    truth, y, prior = _three_classes(4)
    start_labels = WRONG_STARTS[start](y, prior, 12)
    assert adjusted_rand_index(truth, start_labels) == 0.0  # the start is wrong
    # One chain at target acceptance 0.8: the settings the docstring's measurements used.
    fitter = MixtureFitter(
        prior,
        truncation=12,
        assignments=assignments,  # type: ignore[arg-type]
        draws=200,
        tune=200,
        chains=1,
        target_accept=0.8,
    )
    idata = fitter.fit(y, seed=5)
    p = assignment_probabilities(idata, y)
    co = coassignment_matrix(p)
    same = truth[:, None] == truth[None, :]
    assert adjusted_rand_index(truth, _majority_partition(co)) == 1.0
    assert co[same].min() > 0.6 and co[~same].max() < 0.05
    assert posterior_mode(occupied_classes(p, np.random.default_rng(0))) == 3
    # Refit on a subset through set_data (no rebuild), from the same wrong start.
    model = fitter.model
    idata = fitter.fit(y[::2], seed=6)
    assert fitter.model is model
    assert idata.posterior.sizes["draw"] == 200
    co = coassignment_matrix(assignment_probabilities(idata, y[::2]))
    assert adjusted_rand_index(truth[::2], _majority_partition(co)) == 1.0


def test_label_invariant_rhat_on_known_cases() -> None:
    """Constant everywhere: 1; constant per chain but different: huge; by-hand R-hat."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 100))
    shifted = x + np.array([[0.0], [3.0]])  # two chains three sds apart
    draws = xr.Dataset(
        {
            "same": (("chain", "draw"), np.ones((2, 100))),
            "apart": (
                ("chain", "draw", "pair"),
                np.stack([np.zeros((2, 1)), np.ones((2, 1))]).reshape(2, 1, 2).repeat(100, 1),
            ),
            "mixed": (("chain", "draw"), x),
            "shifted": (("chain", "draw"), shifted),
        }
    )
    rhat = label_invariant_rhat(draws)
    assert rhat["same"] == 1.0
    assert rhat["apart"] > 100
    assert rhat["mixed"] == pytest.approx(float(az.rhat(x)))
    assert rhat["mixed"] < 1.05
    # Chains three sds apart: far above any convergence bar.
    assert rhat["shifted"] > 1.5


def test_label_invariant_draws_ignore_relabelling() -> None:
    """Two chains whose classes carry swapped labels agree on every label-invariant quantity."""
    y = np.array([[0.0], [0.1], [5.0]])
    one = {"class_mean": [[0.0], [5.0]], "stick": [0.6]}
    swapped = {"class_mean": [[5.0], [0.0]], "stick": [0.4]}
    chains = [one, swapped]
    idata = az.from_dict(
        posterior={
            "stick": np.array([[c["stick"]] * 4 for c in chains]),
            "class_mean": np.array([[c["class_mean"]] * 4 for c in chains]),
            "class_var": np.full((2, 4, 2, 1), 0.01),
            "alpha": np.ones((2, 4)),
        },
        sample_stats={"lp": np.zeros((2, 4)), "diverging": np.zeros((2, 4), dtype=bool)},
    )
    draws = label_invariant_draws(idata, y, np.random.default_rng(0))
    assert draws["coassigned"].sizes["pair"] == 3
    np.testing.assert_array_equal(draws["coassigned"].values[..., 0], 1.0)  # tasks 0, 1
    np.testing.assert_array_equal(draws["coassigned"].values[..., 1:], 0.0)
    np.testing.assert_array_equal(draws["occupied_classes"].values, 2)
    check = convergence(idata, y, np.random.default_rng(0))
    assert check.rhat == {"alpha": 1.0, "occupied_classes": 1.0, "coassigned": 1.0}
    assert check.converged() and check.divergences == 0
    # Raw class means are not label-invariant: their R-hat sees the swap.
    assert float(az.rhat(idata.posterior[["class_mean"]])["class_mean"].max()) > 100


def test_initial_scales_match_the_conjugate_spreads() -> None:
    """Class means' variance 1/(1/s² + n/s²_within); log-variance ψ′(a + n/2); empty: G0."""
    truth, y, prior = _three_classes(4)
    scales = initial_scales(y, truth, prior, 5)
    within = y[truth == 1].var(axis=0)
    expected = 1.0 / (1.0 / prior.mean_scale**2 + 4 / within)
    np.testing.assert_allclose(scales["class_mean"][1], expected)
    np.testing.assert_allclose(scales["class_mean"][4], prior.mean_scale**2)
    np.testing.assert_allclose(scales["class_var_log__"][0], polygamma(1, prior.var_shape + 2))
    # Stick 0 of 12 tasks: Beta(1 + 4, 1 + 8), log-odds variance ψ′(5) + ψ′(9), on log t by
    # the delta method at v = 5/14, t = −log(1 − v).
    v = 5 / 14
    ratio = (v / -np.log1p(-v)) ** 2
    expected_stick = ratio * (polygamma(1, 5) + polygamma(1, 9))
    assert scales["stick_hazard_log__"][0] == pytest.approx(expected_stick)
    start = initial_values(y, truth, prior, 5)
    jittered = initial_values(y, truth, prior, 5, np.random.default_rng(0))
    z = (jittered["class_mean"] - start["class_mean"]) / np.sqrt(scales["class_mean"])
    assert 0.5 < z.std() < 1.5 and np.all(jittered["stick_hazard"] == start["stick_hazard"])


def test_two_chains_converge_on_well_separated_classes() -> None:
    """The default sampler, 2 chains of 1000 draws, 12 tasks of 3 classes, seeds 1-5: no
    divergence and α's R-hat at most 1.02 in every seed; label-invariant R-hat below 1.05 in
    at least 3 of the 5, with the classes recovered there; α is added from its conditional
    Gamma given the sticks.

    A class is split now and then, and a chain can hold the split for the whole run, so the
    occupied classes and co-assignments mix slowly and R-hat flags that seed. Measured,
    largest label-invariant R-hat at seeds 1-5 (1000 draws, 500 tuning): on an AVX-512
    machine 1.004, 1.021, 1.002, 1.006, 1.008; on the 2026-12-23 machine 1.057, 1.004,
    1.003, 1.686 (one chain held a split class), 1.001. At the fitter's default 300 draws
    (200 tuning) the first machine gave 1.445 at seed 1.
    """
    truth, y, prior = _three_classes(4)
    converged = 0
    for seed in range(1, 6):
        fitter = MixtureFitter(prior, truncation=6, draws=1000, tune=500)
        idata = fitter.fit(y, seed=seed)
        assert idata.posterior.sizes["chain"] == 2 and "alpha" in idata.posterior
        check = convergence(idata, y, np.random.default_rng(0))
        assert check.divergences == 0 and check.rhat["alpha"] <= 1.02, (seed, check)
        if max(check.rhat.values()) >= 1.05:
            continue
        converged += 1
        co = coassignment_matrix(assignment_probabilities(idata, y))
        assert adjusted_rand_index(truth, _majority_partition(co)) == 1.0, seed
        # α | t is Gamma(a + K − 1, b + Σ t): the draws' mean matches the conditionals'.
        t = idata.posterior["stick_hazard"].values
        conditional_mean = (prior.alpha_shape + 5) / (prior.alpha_rate + t.sum(-1))
        alpha = idata.posterior["alpha"].values
        assert abs(alpha.mean() - conditional_mean.mean()) < 4 * alpha.std() / np.sqrt(alpha.size)
    assert converged >= 3


def test_a_dimension_measured_with_no_information_keeps_g0() -> None:
    """Six tasks that agree exactly in dimension 1, through the measurement-error model with
    V = 10⁶ E[σ²] there: the data say nothing about that dimension, so the class's variance
    keeps G0's Inv-Gamma (E[log σ²] = log b − ψ(a)). The thesis's model, fed the same
    numbers as exact, narrows it (about ψ(a + 3) − ψ(a) = 1.08 lower); dimension 0, measured
    exactly in both, agrees between them."""
    prior = ClassPrior.from_niw(2, mean_loc=0.0, kappa=1.0, iw_scale=1.0, iw_dof=3.0)
    rng = np.random.default_rng(4)
    y = np.column_stack([rng.normal(0.3, 0.5, 6), np.zeros(6)])
    noise = np.column_stack([np.zeros(6), np.full(6, 1e6 * prior.expected_var()[1])])
    prior_log_var = np.log(prior.var_rate[1]) - float(polygamma(0, prior.var_shape[1]))

    def task_log_var(idata: az.InferenceData, noise: np.ndarray | None) -> np.ndarray:
        """E[log σ²_{c_i}] per draw and dimension, over the tasks' assignment probabilities
        (label-invariant)."""
        probs = assignment_probabilities(idata, y, noise)  # draws x tasks x K
        log_var = np.log(idata.posterior["class_var"].values.reshape(len(probs), -1, 2))
        return np.asarray(np.einsum("sik,skd->sd", probs, log_var) / y.shape[0])

    measured = MixtureFitter(prior, truncation=3, draws=500, tune=300)
    with_noise = task_log_var(measured.fit(y, seed=3, estimate_var=noise), noise)
    plain = task_log_var(MixtureFitter(prior, truncation=3, draws=500, tune=300).fit(y, 3), None)
    assert abs(with_noise[:, 1].mean() - prior_log_var) < 0.3, with_noise[:, 1].mean()
    assert plain[:, 1].mean() < prior_log_var - 0.5, plain[:, 1].mean()
    assert abs(with_noise[:, 0].mean() - plain[:, 0].mean()) < 0.3
    with pytest.raises(ValueError, match="estimate_var must be given on every fit or on none"):
        measured.fit(y, seed=4)


def test_a_class_of_the_hierarchy_integrated_over_every_draw() -> None:
    """class_params="posterior" on two hand-made draws, the second with its labels swapped:
    the moments over the class's tasks and both draws, by hand, whatever the labels."""
    prior = ClassPrior.from_niw(1, mean_loc=0.0, kappa=1.0, iw_scale=1.0, iw_dof=3.0)
    y = np.array([[-2.0], [-2.2], [3.0]])
    mean = np.array([[-2.0, 3.0], [3.2, -1.8]])  # draws x K (D = 1)
    var = np.array([[0.1, 0.2], [0.3, 0.05]])
    idata = az.from_dict(
        posterior={
            "stick": np.array([[[0.6], [0.4]]]),
            "class_mean": mean[None, :, :, None],
            "class_var": var[None, :, :, None],
            "alpha": np.ones((1, 2)),
        },
    )
    probs = assignment_probabilities(idata, y)  # near one-hot: classes far apart
    h = Hierarchy.from_draw(idata, y, 0, prior, class_params="posterior")
    assert h.counts.tolist() == [2.0, 1.0]
    for row, tasks in enumerate(([0, 1], [2])):
        first = second = 0.0
        for s in range(2):
            for i in tasks:
                first += probs[s, i] @ mean[s]
                second += probs[s, i] @ (mean[s] ** 2 + var[s])
        first, second = first / (2 * len(tasks)), second / (2 * len(tasks))
        assert h.means[row, 0] == pytest.approx(first, rel=1e-12)
        assert h.variances[row, 0] == pytest.approx(second - first**2, rel=1e-12)
    # Tasks 0, 1 sit with class 0 in draw 0 and class 1 in draw 1: (−2.0, 0.1) and (−1.8, 0.05).
    assert h.means[0, 0] == pytest.approx(-1.9, abs=1e-3)
    assert h.variances[0, 0] == pytest.approx(0.075 + 0.01, abs=1e-3)
