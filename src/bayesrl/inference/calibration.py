"""Simulation-based calibration (SBC; Talts, Betancourt, Simpson, Vehtari & Gelman 2018).

If θ̃ ~ p(θ), ỹ ~ p(y | θ̃) and θ_1..θ_L are exact draws of p(θ | ỹ), the rank
r = #{l : f(θ_l) < f(θ̃)} of any quantity f is uniform on {0, …, L} (Talts et al., thm. 1).
A fitter that is biased, over- or under-dispersed, or stuck in part of the posterior bends
the rank histogram: a smile (under-dispersed), a frown (over-dispersed), a slope (biased).
This module runs that check on our own fitters, not on a ``pm.Model`` alone:

- :func:`simulation_based_calibration` draws ``n_sims`` (truth, data) pairs with a
  simulator, fits each data set with a fitter, thins the posterior draws to L evenly spaced
  ones (Talts et al., sec. 4.2: the thinning keeps autocorrelation from distorting the
  ranks) and keeps truths and thinned draws (:class:`Simulations`);
- :meth:`Simulations.ranks` computes the rank statistic, with ties (discrete quantities such
  as a co-assignment indicator) broken uniformly at random, which keeps it uniform;
- :func:`uniformity` tests the ranks: Pearson's χ² on equal-probability bins and the
  Kolmogorov–Smirnov test on the normalised ranks (r + u)/(L + 1), u ~ U(0, 1), which are
  exactly U(0, 1) under calibration. Each component of a quantity (a task pair, a task's
  mean, a coordinate of θ) is tested on its own and the smallest p-value is
  Bonferroni-corrected, valid whatever the dependence between components;
- :func:`shifted` and :func:`scaled` turn the draws of a correct fitter into those of a
  deliberately wrong one (shifted by a number of posterior standard deviations, or over- or
  under-dispersed about the posterior mean), the negative control the test must reject.

Why not ``simuk`` (the ArviZ project's SBC package, 0.2): it draws the truth and the data by
``pm.sample_prior_predictive`` of a ``pm.Model`` and refits with ``pm.sample`` on
``pm.observe(model, data)``, ranking every free variable. Our fitters are not that:
:class:`~bayesrl.inference.mdp_mixture.MixtureFitter` starts its chains from a partition,
sets its own mass matrix, and draws α from its conditional after sampling; the quantities
worth ranking for a mixture are the label-invariant ones (the class means and sticks are
exchangeable between labels, their ranks meaningless); and the preference posterior is
sampled by nutpie on an importance-sampled trajectory bank whose data (queries answered by
an automated expert) no PyMC prior predictive produces. simuk also neither thins nor tests
uniformity. What we keep is its protocol: fixed per-simulation seeds, ranks of the prior
draw among posterior draws.

The two models (mixture of ch. 3, preference likelihood of ch. 6) have simulators and fitters
here (:func:`mixture_simulator`, :func:`mixture_fitter`, :func:`preference_simulator`,
:func:`preference_fitter`); the preference simulator takes the query design and the expert's
answers as functions, since the automated expert belongs to :mod:`bayesrl.policies`.

The role model of ch. 4 has no SBC: its target q(θ, c, φ) ∝ Û(θ_c) G0(θ) Π_u P(c_u | c_−u, φ)
(eq. 4.6) is not a posterior of any data-generating process. Û is an importance-sampled
expected return, not the density of an observation given θ, and the kernel-weighted CRP
term is a product of conditionals (a pseudo-likelihood) with no joint distribution of the
assignments to draw a "true" c from, so there is no (θ̃, ỹ) pair to simulate.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from bayesrl.inference.mdp_mixture import (
    MixtureFitter,
    assignment_probabilities,
    sample_assignments,
)
from bayesrl.inference.preference import PreferencePosterior, SamplerSettings
from bayesrl.inference.preference_bank import BankSpec
from bayesrl.models.mdp_mixture import ClassPrior
from bayesrl.models.preference import (
    PRIOR_MU,
    PRIOR_SIGMA,
    SIGMA_R,
    TrajectoryPreferenceQuery,
)
from bayesrl.utils import FloatArray, IntArray, check_integer, check_positive, check_positive_int

#: ``simulate(rng) -> (truth, data)``: one draw of the parameters from the prior and of the
#: data given them; ``truth`` maps each quantity to its value (any shape).
Simulator = Callable[[np.random.Generator], tuple[dict[str, Any], Any]]
#: ``fit(data, seed) -> draws``: each quantity's posterior draws, ``S x <truth's shape>``.
Fitter = Callable[[Any, int], dict[str, Any]]


# ------------------------------------------------------------------------------ the driver


def thin(draws: NDArray[Any], n_draws: int) -> NDArray[Any]:
    """``n_draws`` evenly spaced rows of ``draws`` (``S x ...``), first and last included.

    >>> thin(np.arange(10), 4).tolist()
    [0, 3, 6, 9]
    """
    draws = np.asarray(draws)
    check_positive_int("n_draws", n_draws)
    if len(draws) < n_draws:
        raise ValueError(f"cannot thin {len(draws)} posterior draws to n_draws={n_draws}")
    return draws[np.round(np.linspace(0, len(draws) - 1, n_draws)).astype(np.int64)]


def rank_statistic(truth: FloatArray, draws: FloatArray, rng: np.random.Generator) -> IntArray:
    """Rank of ``truth`` (``m``) among ``draws`` (``L x m``) per component: ``m`` in [0, L].

    #{l : draw_l < truth} plus, for draws equal to the truth, a uniform share of the ties
    (uniform on {0, …, #ties}): a discrete quantity's rank is then uniform under calibration
    too (Talts et al., sec. 4.1).
    """
    truth, draws = np.asarray(truth, dtype=float), np.asarray(draws, dtype=float)
    below = np.sum(draws < truth, axis=0)
    ties = np.sum(draws == truth, axis=0)
    return np.asarray(below + rng.integers(0, ties + 1), dtype=np.int64)


@dataclass(frozen=True)
class Simulations:
    """Truths and thinned posterior draws of an SBC run, per quantity.

    Attributes:
        truths: quantity -> ``n_sims x m`` the prior draws (each truth flattened to m).
        draws: quantity -> ``n_sims x L x m`` the thinned posterior draws.
        seconds: wall time of the simulations and fits.
    """

    truths: dict[str, FloatArray]
    draws: dict[str, FloatArray]
    seconds: float = float("nan")

    @property
    def n_sims(self) -> int:
        return len(next(iter(self.truths.values())))

    @property
    def n_draws(self) -> int:
        """L, the thinned posterior draws per simulation."""
        return int(next(iter(self.draws.values())).shape[1])

    def ranks(self, seed: int = 0) -> dict[str, IntArray]:
        """Each quantity's ranks ``n_sims x m`` in [0, L] (:func:`rank_statistic`)."""
        rng = np.random.default_rng(seed)
        return {
            name: np.stack(
                [rank_statistic(t, d, rng) for t, d in zip(truth, self.draws[name], strict=True)]
            )
            for name, truth in self.truths.items()
        }

    def with_draws(self, draws: dict[str, FloatArray]) -> Simulations:
        """The same truths with other draws (e.g. a deliberately wrong sampler's)."""
        return Simulations(self.truths, {**self.draws, **draws}, self.seconds)


def simulation_based_calibration(
    simulate: Simulator,
    fit: Fitter,
    n_sims: int,
    n_draws: int,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> Simulations:
    """Run SBC: ``n_sims`` times draw (truth, data), fit, keep ``n_draws`` thinned draws.

    Simulation s draws from ``np.random.default_rng([seed, s])`` and fits with its own seed,
    so a run is reproducible and its simulations independent of each other.

    Args:
        simulate: the prior and the data-generating process (:data:`Simulator`).
        fit: the inference under test (:data:`Fitter`); each quantity of the truth must be
            among its draws.
        n_sims: simulations.
        n_draws: L, posterior draws kept per simulation (the rank takes L + 1 values).
        seed: the run's seed.
        progress: called with the number of simulations done.
    """
    check_positive_int("n_sims", n_sims)
    check_positive_int("n_draws", n_draws)
    truths: dict[str, list[FloatArray]] = {}
    draws: dict[str, list[FloatArray]] = {}
    start = time.perf_counter()
    for s in range(n_sims):
        rng = np.random.default_rng([seed, s])
        truth, data = simulate(rng)
        posterior = fit(data, int(rng.integers(2**31)))
        for name, value in truth.items():
            if name not in posterior:
                raise KeyError(f"the fitter returned no draws of {name!r}: {sorted(posterior)}")
            value = np.asarray(value, dtype=float).reshape(-1)
            kept = thin(np.asarray(posterior[name], dtype=float), n_draws).reshape(n_draws, -1)
            if kept.shape[1] != value.size:
                raise ValueError(
                    f"{name}: the truth has {value.size} components, the draws {kept.shape[1]}"
                )
            truths.setdefault(name, []).append(value)
            draws.setdefault(name, []).append(kept)
        if progress is not None:
            progress(s + 1)
    return Simulations(
        {k: np.stack(v) for k, v in truths.items()},
        {k: np.stack(v) for k, v in draws.items()},
        time.perf_counter() - start,
    )


@dataclass(frozen=True)
class Uniformity:
    """Tests of one quantity's ranks against the uniform distribution on {0, …, L}.

    Attributes:
        chi2_p, ks_p: ``m`` per-component p-values of the χ² and KS tests.
        chi2_p_min, ks_p_min: the smallest of each, Bonferroni-corrected (times m, at most 1).
        n_sims, n_draws, bins: the simulations, L, and the χ² bins.
    """

    chi2_p: FloatArray
    ks_p: FloatArray
    n_sims: int
    n_draws: int
    bins: int
    chi2_p_min: float = field(init=False)
    ks_p_min: float = field(init=False)

    def __post_init__(self) -> None:
        m = len(self.chi2_p)
        object.__setattr__(self, "chi2_p_min", float(min(1.0, m * np.min(self.chi2_p))))
        object.__setattr__(self, "ks_p_min", float(min(1.0, m * np.min(self.ks_p))))

    def calibrated(self, level: float = 0.01) -> bool:
        """Neither corrected p-value below ``level``."""
        return min(self.chi2_p_min, self.ks_p_min) >= level


def rank_bins(n_draws: int, bins: int) -> IntArray:
    """The χ² bin of each rank 0..L: ``bins`` contiguous groups of as equal size as can be."""
    check_positive_int("bins", bins)
    if bins > n_draws + 1:
        raise ValueError(f"bins={bins} exceeds the L + 1 = {n_draws + 1} possible ranks")
    return np.asarray((np.arange(n_draws + 1) * bins) // (n_draws + 1), dtype=np.int64)


def uniformity(ranks: IntArray, n_draws: int, bins: int = 10, seed: int = 0) -> Uniformity:
    """χ² and KS tests of ``ranks`` (``n_sims x m``, in [0, ``n_draws``]) per component.

    χ²: the ranks grouped into ``bins`` contiguous bins (:func:`rank_bins`), each expected
    to hold n_sims · (its ranks)/(L + 1). KS: (r + u)/(L + 1) with u ~ U(0, 1) against
    U(0, 1), exact for a uniform discrete rank.
    """
    ranks = np.asarray(ranks)
    if ranks.ndim == 1:
        ranks = ranks[:, None]
    check_integer("n_draws", n_draws, 1)
    if ranks.min() < 0 or ranks.max() > n_draws:
        raise ValueError(f"ranks must lie in [0, {n_draws}], got [{ranks.min()}, {ranks.max()}]")
    n_sims = ranks.shape[0]
    group = rank_bins(n_draws, bins)
    expected = np.bincount(group, minlength=bins) * n_sims / (n_draws + 1)
    rng = np.random.default_rng(seed)
    chi2, ks = [], []
    for r in ranks.T:
        observed = np.bincount(group[r], minlength=bins)
        chi2.append(stats.chisquare(observed, expected).pvalue)
        u = (r + rng.random(n_sims)) / (n_draws + 1)
        ks.append(stats.kstest(u, "uniform").pvalue)
    return Uniformity(np.array(chi2), np.array(ks), n_sims, n_draws, bins)


def shifted(sims: Simulations, names: Sequence[str], by: float = 1.0) -> Simulations:
    """A biased sampler: each simulation's draws moved by ``by`` posterior sds (per component)."""
    return sims.with_draws(
        {n: sims.draws[n] + by * sims.draws[n].std(axis=1, keepdims=True) for n in names}
    )


def scaled(sims: Simulations, names: Sequence[str], factor: float) -> Simulations:
    """An over- (``factor`` > 1) or under-dispersed sampler: draws scaled about their mean."""
    check_positive("factor", factor)
    out = {}
    for n in names:
        mean = sims.draws[n].mean(axis=1, keepdims=True)
        out[n] = mean + factor * (sims.draws[n] - mean)
    return sims.with_draws(out)


# ------------------------------------------------------------------ the MDP class mixture


def simulate_mixture(
    prior: ClassPrior,
    n_tasks: int,
    truncation: int,
    rng: np.random.Generator,
    estimate_var: FloatArray | None = None,
) -> tuple[dict[str, Any], Any]:
    """One draw of the generative model of :func:`~bayesrl.models.mdp_mixture.build_mdp_mixture`.

    α ~ Gamma(a, b); v_k ~ Beta(1, α), k < K, and π by stick-breaking (the K-th stick the
    rest); class means and variances from G0; c_i ~ Categorical(π); M̂_i ~ N(μ_ci, diag σ²_ci),
    or, with measurement variances V (``estimate_var``, ``n_tasks x D``, known to the
    fitter), M̂_i ~ N(μ_ci, diag(σ²_ci + V_i)).

    Returns:
        The label-invariant truth (:func:`mixture_quantities`' names) and the data: the
        ``n_tasks x D`` estimates, or the pair (estimates, V) with ``estimate_var``.
    """
    alpha = rng.gamma(prior.alpha_shape, 1.0 / prior.alpha_rate)
    v = rng.beta(1.0, alpha, size=truncation - 1)
    weights = np.append(v, 1.0) * np.concatenate([[1.0], np.cumprod(1.0 - v)])
    c = rng.choice(truncation, size=n_tasks, p=weights / weights.sum())
    mean, var = prior.sample(truncation, rng)
    noise = None if estimate_var is None else np.asarray(estimate_var, dtype=float)
    estimates = rng.normal(mean[c], np.sqrt(var[c] + (0.0 if noise is None else noise)))
    truth = _label_invariant(np.array([alpha]), c[None], mean[None], var[None])
    return {k: v[0] for k, v in truth.items()}, (estimates if noise is None else (estimates, noise))


def _label_invariant(
    alpha: FloatArray, c: IntArray, mean: FloatArray, var: FloatArray
) -> dict[str, FloatArray]:
    """The label-invariant quantities of S draws (``S x ...``) of α (``S``), the assignments
    ``c`` (``S x n``) and the class parameters (``S x K x D``): α, the number of occupied
    classes, the co-assignment indicator of every task pair i < j, and each task's class
    mean and log-variance (``S x (n·D)``)."""
    i, j = np.triu_indices(c.shape[1], 1)
    task_mean = np.take_along_axis(mean, c[..., None], axis=1)
    task_var = np.take_along_axis(var, c[..., None], axis=1)
    return {
        "alpha": np.asarray(alpha, dtype=float),
        "occupied_classes": np.array([len(np.unique(row)) for row in c], dtype=float),
        "coassigned": (c[:, i] == c[:, j]).astype(float),
        "task_mean": task_mean.reshape(len(c), -1),
        "task_log_var": np.log(task_var).reshape(len(c), -1),
    }


def mixture_simulator(
    prior: ClassPrior, n_tasks: int, truncation: int, estimate_var: FloatArray | None = None
) -> Simulator:
    """:func:`simulate_mixture` as a :data:`Simulator` (``estimate_var``: the same known
    measurement variances in every simulation)."""
    check_positive_int("n_tasks", n_tasks)
    check_integer("truncation", truncation, 2)
    if estimate_var is not None and np.shape(estimate_var) != (n_tasks, prior.dim):
        raise ValueError(
            f"estimate_var must be n_tasks x D = {(n_tasks, prior.dim)}, "
            f"got {np.shape(estimate_var)}"
        )
    return lambda rng: simulate_mixture(prior, n_tasks, truncation, rng, estimate_var)


def mixture_quantities(
    idata: Any,
    estimates: FloatArray,
    rng: np.random.Generator,
    estimate_var: FloatArray | None = None,
) -> dict[str, FloatArray]:
    """The label-invariant quantities of each posterior draw (``S x ...``).

    One assignment vector per draw from its Pr(c_i = k | draw)
    (:func:`~bayesrl.inference.mdp_mixture.sample_assignments`), then the quantities of
    :func:`simulate_mixture`'s truth under it.
    """
    c = sample_assignments(assignment_probabilities(idata, estimates, estimate_var), rng)
    post = idata.posterior
    mean = post["class_mean"].values.reshape(len(c), *post["class_mean"].shape[2:])
    var = post["class_var"].values.reshape(len(c), *post["class_var"].shape[2:])
    return _label_invariant(post["alpha"].values.reshape(-1), c, mean, var)


def mixture_fitter(fitter: MixtureFitter) -> Fitter:
    """``fitter.fit`` (the default between-task refit, model compiled once and reused) as a
    :data:`Fitter` of the label-invariant quantities. Data given as a pair (estimates, V)
    fit the measurement-error model."""

    def fit(data: Any, seed: int) -> dict[str, Any]:
        estimates, noise = data if isinstance(data, tuple) else (data, None)
        idata = fitter.fit(estimates, seed=seed, estimate_var=noise)
        return mixture_quantities(idata, estimates, np.random.default_rng(seed), noise)

    return fit


# ------------------------------------------------------------------ the preference likelihood

#: ``make_query(rng) -> query``: the query design (it must not look at the true θ*).
QueryDesign = Callable[[np.random.Generator], TrajectoryPreferenceQuery]
#: ``answer(theta_star, query, rng) -> y``: the expert's response, 1 if ξ_i is preferred.
Expert = Callable[[FloatArray, TrajectoryPreferenceQuery, np.random.Generator], int]


def preference_simulator(
    dim: int,
    make_query: QueryDesign,
    answer: Expert,
    n_queries: int,
    prior_mu: float = PRIOR_MU,
    prior_sigma: float = PRIOR_SIGMA,
) -> Simulator:
    """θ* ~ N(μ, σ² I), ``n_queries`` queries from ``make_query`` answered by ``answer``.

    The data are ``(queries, y)``; the truth is ``{"theta": θ*}``.
    """
    check_positive_int("dim", dim)
    check_positive_int("n_queries", n_queries)
    check_positive("prior_sigma", prior_sigma)

    def simulate(rng: np.random.Generator) -> tuple[dict[str, Any], Any]:
        theta = prior_mu + prior_sigma * rng.standard_normal(dim)
        queries = [make_query(rng) for _ in range(n_queries)]
        y = np.array([answer(theta, q, rng) for q in queries], dtype=np.int64)
        return {"theta": theta}, (queries, y)

    return simulate


def preference_fitter(
    spec: BankSpec,
    settings: SamplerSettings,
    prior_mu: float = PRIOR_MU,
    prior_sigma: float = PRIOR_SIGMA,
    sigma_r: float = SIGMA_R,
    sequential: bool = False,
) -> Fitter:
    """A fresh :class:`~bayesrl.inference.preference.PreferencePosterior` per data set.

    ``sequential=False``: one update on all queries (its bank proposals all from the prior);
    ``sequential=True``: an update after every answer, as the active learner runs it (each
    bank refreshed from the previous posterior). The draws are the last update's θ sample.
    """

    def fit(data: tuple[list[TrajectoryPreferenceQuery], IntArray], seed: int) -> dict[str, Any]:
        queries, y = data
        posterior = PreferencePosterior(
            spec,
            prior_mu=prior_mu,
            prior_sigma=prior_sigma,
            sigma_r=sigma_r,
            settings=settings,
            rng=np.random.default_rng(seed),
        )
        for n in range(1, len(queries) + 1) if sequential else [len(queries)]:
            posterior.update(queries[:n], y[:n])
        return {"theta": posterior.samples}

    return fit


__all__ = [
    "Simulations",
    "Uniformity",
    "mixture_fitter",
    "mixture_quantities",
    "mixture_simulator",
    "preference_fitter",
    "preference_simulator",
    "rank_statistic",
    "scaled",
    "shifted",
    "simulate_mixture",
    "simulation_based_calibration",
    "thin",
    "uniformity",
]
