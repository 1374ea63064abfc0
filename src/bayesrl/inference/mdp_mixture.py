"""Fitting the MDP class mixture of ch. 3 between tasks (alg. 3, line 10; sec. 3.4).

:class:`MixtureFitter` samples Pr(Ψ | M̂_1..M̂_i) with ``pm.sample`` on the model of
:mod:`bayesrl.models.mdp_mixture`, built once and refitted on a growing set of tasks through
``pm.set_data``. Every chain starts from one partition of the tasks, cut from an
average-linkage dendrogram where G0 finds two tasks equally likely to share a class or not
(:func:`initial_partition`), with its class means jittered by their posterior spread: a
chain can stay in the mode it starts in (moving a class's members at once is a rare event
for either sampler), so the start decides which mode is explored first (docs/decisions.md).
Several chains from the same partition therefore check convergence within its mode, not
that no better mode exists. The returned Ψ̂ is the draw of highest posterior density
(sec. 3.4, :func:`hpd_draw`), reduced to its occupied classes (:class:`Hierarchy`).
Summaries and convergence checks are label-invariant (:func:`coassignment_matrix`,
:func:`occupied_classes`, :func:`convergence`).

The exact within-task posteriors given the fitted hierarchy are in
:mod:`bayesrl.inference.task_posterior`.
"""

from __future__ import annotations

import time
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import arviz as az
import numpy as np
import pymc as pm
import xarray as xr
from pymc import pytensorf
from pymc.blocking import DictToArrayBijection
from pymc.step_methods.hmc.integration import CpuLeapfrogIntegrator
from pymc.step_methods.hmc.quadpotential import QuadPotentialDiagAdapt
from pytensor.graph.replace import graph_replace
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.special import polygamma

from bayesrl.models.mdp_mixture import (
    Assignments,
    ClassPrior,
    build_mdp_mixture,
    concentration_posterior,
)
from bayesrl.utils import FloatArray, IntArray, check_positive_int

#: How a new task's new class enters its class posterior (:meth:`Hierarchy.candidates`).
NewClass = Literal["predictive", "auxiliary"]
#: What a class of the hierarchy is for a new task (:meth:`Hierarchy.from_draw`).
ClassParams = Literal["predictive", "draw", "posterior"]

# ------------------------------------------------------------------------------ between tasks


def initial_partition(estimates: FloatArray, prior: ClassPrior, truncation: int) -> IntArray:
    """A start partition: average-linkage clusters cut where G0 finds "same class" and
    "different classes" equally likely.

    Estimates are whitened by the within-class scale a_d = 2E[σ²_d]; the difference of two
    whitened tasks is then N(0, I) within a class and N(0, diag(b_d/a_d)),
    b_d = a_d + 2s_d², across classes. The densities are equal at the radius r with
    r² = Σ_d log(b_d/a_d) / mean_d(1 − a_d/b_d) (exact when all dimensions share a and b);
    clusters further apart than r are not merged, and at most ``truncation`` are kept.
    """
    n = len(estimates)
    if n == 1:
        return np.zeros(1, dtype=np.int64)
    a = 2.0 * prior.expected_var()
    b = a + 2.0 * np.asarray(prior.mean_scale) ** 2
    cut = np.sqrt(np.sum(np.log(b / a)) / np.mean(1.0 - a / b))
    tree = linkage(np.asarray(estimates) / np.sqrt(a), method="average")
    labels = fcluster(tree, t=cut, criterion="distance")
    if labels.max() > truncation:
        labels = fcluster(tree, t=truncation, criterion="maxclust")
    return (labels - 1).astype(np.int64)


def initial_values(
    estimates: FloatArray,
    labels: IntArray,
    prior: ClassPrior,
    truncation: int,
    rng: np.random.Generator | None = None,
) -> dict[str, FloatArray]:
    """A chain's start: occupied classes at their tasks' means, the rest at G0's means.

    Stick fractions give each occupied class its share of the tasks; variances start at
    E[σ²] of G0 (a single task per class carries no variance information). With ``rng``,
    the start is jittered within the start partition's mode: each class mean moves by one
    draw of its approximate posterior spread (:func:`initial_scales`), so chains begin at
    different points of the same partition.
    """
    dim = prior.dim
    mean = np.tile(np.asarray(prior.mean_loc, dtype=float), (truncation, 1))
    var = np.tile(prior.expected_var(), (truncation, 1))
    counts = np.bincount(labels, minlength=truncation).astype(float)
    for k in np.unique(labels):
        mean[k] = estimates[labels == k].mean(axis=0)
    if rng is not None:
        spread = initial_scales(estimates, labels, prior, truncation)["class_mean"]
        mean = mean + np.sqrt(spread) * rng.standard_normal(mean.shape)
    share = (counts + 0.5) / (counts + 0.5).sum()
    remaining = 1.0 - np.concatenate([[0.0], np.cumsum(share)[:-1]])
    stick = np.clip(share[:-1] / remaining[:-1], 1e-3, 1 - 1e-3)
    assert mean.shape == (truncation, dim)
    return {"class_mean": mean, "class_var": var, "stick_hazard": -np.log1p(-stick)}


def initial_scales(
    estimates: FloatArray, labels: IntArray, prior: ClassPrior, truncation: int
) -> dict[str, FloatArray]:
    """Approximate posterior variances on the sampler's space, given the start partition.

    Keyed by value variable: class means Var(μ_k | σ²_k = s²_k, n_k tasks) with s²_k the
    class's sample variance (G0's E[σ²] for a single task); log-variances the log-Inv-Gamma
    variance ψ′(a_d + n_k/2); stick hazards from v_k ~ Beta(1 + n_k, 1 + n_{>k}) (α at 1),
    whose log-odds have variance ψ′(1 + n_k) + ψ′(1 + n_{>k}) (ψ′ the trigamma function),
    times (d log t / d logit v)² = (v/t)² at the Beta mean for log t_k = log(−log(1 − v_k)).
    Empty classes get G0's own spread. NUTS's diagonal mass matrix starts here instead of at
    the identity, which the class means' posterior spread undercuts by two orders of
    magnitude.
    """
    y = np.asarray(estimates, dtype=float)
    n = np.bincount(labels, minlength=truncation).astype(float)
    expected = prior.expected_var()
    within = np.array(
        [y[labels == k].var(axis=0) if n[k] > 1 else expected for k in range(truncation)]
    )
    prior_var = np.asarray(prior.mean_scale, dtype=float) ** 2
    mean_var = 1.0 / (1.0 / prior_var + n[:, None] / np.maximum(within, 1e-12))
    log_var = polygamma(1, np.asarray(prior.var_shape, dtype=float)[None] + n[:, None] / 2)
    a, b = 1.0 + n[:-1], 1.0 + n[::-1].cumsum()[::-1][1:]
    v = a / (a + b)
    hazard = -np.log1p(-v)
    log_hazard = (v / hazard) ** 2 * (polygamma(1, a) + polygamma(1, b))
    return {"stick_hazard_log__": log_hazard, "class_mean": mean_var, "class_var_log__": log_var}


def _unconstrained(values: dict[str, FloatArray]) -> dict[str, FloatArray]:
    """:func:`initial_values` on the sampler's space (the model's interval and log transforms)."""
    return {
        "stick_hazard_log__": np.log(values["stick_hazard"]),
        "class_mean": values["class_mean"],
        "class_var_log__": np.log(values["class_var"]),
    }


def _start_potential(
    step: pm.NUTS, start: dict[str, FloatArray], scales: dict[str, FloatArray]
) -> None:
    """Give ``step`` a diagonal mass-matrix adaptation that starts from ``scales``."""
    names = [v.name for v in step.vars]
    point = _unconstrained(start)
    mean = DictToArrayBijection.map({k: point[k] for k in names}).data
    diag = DictToArrayBijection.map({k: scales[k] for k in names}).data
    step.potential = QuadPotentialDiagAdapt(len(diag), mean, diag, 10, rng=step.rng)
    step.integrator = CpuLeapfrogIntegrator(step.potential, step._logp_dlogp_func)


def shrunk_estimates(
    estimates: FloatArray, estimate_var: FloatArray, prior: ClassPrior
) -> FloatArray:
    """Each estimate combined with G0's predictive N(m, s² + E[σ²]) by precision, per dimension.

    The posterior mean of a task's parameters under G0 given a measurement y_i with variance
    V_i: y_i itself where V_i = 0, G0's mean where V_i is huge. Used for the sampler's start
    (partition and class means), not in the model.
    """
    y = np.asarray(estimates, dtype=float)
    v = np.asarray(estimate_var, dtype=float)
    s0 = np.asarray(prior.mean_scale, dtype=float) ** 2 + prior.expected_var()
    return np.asarray((s0 * y + v * np.asarray(prior.mean_loc, dtype=float)) / (s0 + v))


@dataclass
class MixtureFitter:
    """The DP mixture built once, refitted on each new set of task estimates (alg. 3, line 10).

    Every chain starts in the partition of :func:`initial_partition`, its class means
    jittered by their posterior spread (:func:`initial_values`), with NUTS's mass matrix
    started at :func:`initial_scales`. Chains that share the start partition test
    convergence within that partition's mode; a better mode none of them visits is not
    detected (the module docstring). α is drawn per draw from its conditional given the
    sticks (:func:`~bayesrl.models.mdp_mixture.concentration_posterior`) and added to the
    posterior as ``alpha``.

    Args:
        prior: G0 and the concentration prior.
        truncation: K sticks of the truncated DP.
        assignments: "marginal" (NUTS on the summed-out mixture, the default: compiled once,
            the higher ESS per second, see docs/decisions.md; its per-draw assignment
            probabilities give a Rao-Blackwellised co-assignment matrix) or "explicit"
            (``CategoricalGibbsMetropolis`` on c, NUTS on the rest, built for each fit).
        draws, tune, chains: ``pm.sample``'s budget per chain; chains run one after the
            other in this process (``cores=1``).
        target_accept: NUTS's target acceptance.
    """

    prior: ClassPrior
    truncation: int = 10
    assignments: Assignments = "marginal"
    draws: int = 300
    tune: int = 200
    chains: int = 2
    target_accept: float = 0.8
    model: pm.Model | None = field(default=None, init=False, repr=False)
    last_wall_time: float = field(default=float("nan"), init=False)
    _step: Any = field(default=None, init=False, repr=False)

    def fit(
        self,
        estimates: FloatArray,
        seed: int,
        progressbar: bool = False,
        estimate_var: FloatArray | None = None,
    ) -> az.InferenceData:
        """Sample Pr(Ψ | M̂); returns ArviZ InferenceData (``posterior``, ``sample_stats``).

        ``estimate_var`` gives each estimate's measurement variance V_i (the
        measurement-error model of :func:`~bayesrl.models.mdp_mixture.build_mdp_mixture`);
        a fitter that got it on its first call needs it on every call, and one that did
        not refuses it. The start partition and class means are then taken from the
        estimates shrunk to G0's predictive by their V (:func:`shrunk_estimates`), so that a
        dimension a task barely measured does not set its distance to the others.

        The marginalised model's NUTS step is built (its logp and gradient compiled) on the
        first call and reused afterwards: the task estimates are shared data, so a refit on
        more tasks costs only sampling. The explicit model's Gibbs step is shaped by the
        number of tasks, so its compound step is built and compiled on each call. The
        deterministic π is not traced; it is recomputed from the sticks by
        :func:`class_weights`. ``last_wall_time`` covers everything from the step's
        potential to α's draws.
        """
        estimates = np.asarray(estimates, dtype=float)
        if estimates.ndim != 2 or len(estimates) == 0:
            raise ValueError(
                f"estimates must be a non-empty n_tasks x D array, got shape {estimates.shape}"
            )
        check_positive_int("chains", self.chains)
        measured = estimate_var is not None
        if self.model is not None and measured != ("estimate_var" in self.model.named_vars):
            raise ValueError(
                "estimate_var must be given on every fit or on none: this fitter's model was "
                f"built {'with' if not measured else 'without'} measurement variances"
            )
        data = {"estimates": estimates}
        if estimate_var is not None:
            data["estimate_var"] = np.asarray(estimate_var, dtype=float)
        if self.model is None:
            self.model = build_mdp_mixture(
                estimates, self.prior, self.truncation, self.assignments, estimate_var
            )
        else:
            pm.set_data(data, model=self.model, coords={"task": np.arange(len(estimates))})
        rng = np.random.default_rng(seed)
        start_y = (
            estimates
            if estimate_var is None
            else shrunk_estimates(estimates, estimate_var, self.prior)
        )
        labels = initial_partition(start_y, self.prior, self.truncation)
        starts: list[dict[str, Any]] = [
            initial_values(start_y, labels, self.prior, self.truncation, rng)
            for _ in range(self.chains)
        ]
        scales = initial_scales(start_y, labels, self.prior, self.truncation)
        names = ["stick_hazard", "class_mean", "class_var"]
        start = time.perf_counter()
        with self.model:
            if self.assignments == "marginal":
                if self._step is None:
                    self._step = pm.NUTS(target_accept=self.target_accept)
                nuts = step = self._step
            else:
                for init in starts:
                    init["assignment"] = labels
                nuts = pm.NUTS(
                    [self.model[name] for name in names], target_accept=self.target_accept
                )
                step = [nuts, pm.CategoricalGibbsMetropolis([self.model["assignment"]])]
                names.append("assignment")
            _start_potential(nuts, starts[0], scales)
            idata = pm.sample(
                step=step,
                var_names=[*names, "stick"],
                draws=self.draws,
                tune=self.tune,
                chains=self.chains,
                cores=1,
                initvals=starts,
                random_seed=seed,
                progressbar=progressbar,
                compute_convergence_checks=False,
            )
        shape, rate = concentration_posterior(
            _group(idata, "posterior")["stick_hazard"].values,
            self.prior.alpha_shape,
            self.prior.alpha_rate,
        )
        _group(idata, "posterior")["alpha"] = (("chain", "draw"), rng.gamma(shape, 1.0 / rate))
        self.last_wall_time = time.perf_counter() - start
        return idata


def _group(idata: az.InferenceData, name: str) -> Any:
    """A group of ``idata`` (``posterior``, ``sample_stats``), typed for mypy."""
    return getattr(idata, name)


def _stack(idata: az.InferenceData, name: str) -> FloatArray:
    """``chain x draw x ...`` → ``(chain·draw) x ...``."""
    values = _group(idata, "posterior")[name].values
    return values.reshape(-1, *values.shape[2:])


def class_weights(idata: az.InferenceData) -> FloatArray:
    """π of every draw from its sticks (the model's stick-breaking): ``draws x K``.

    From the hazards t = −log(1 − v) where the posterior has them (the remainders are then
    exp(−Σt), exact where 1 − v would round to 0), else from the stick fractions v.
    """
    if "stick_hazard" in _group(idata, "posterior"):
        t = _stack(idata, "stick_hazard")
    else:
        t = -np.log1p(-_stack(idata, "stick"))
    remaining = np.exp(-np.concatenate([np.zeros((len(t), 1)), np.cumsum(t, axis=1)], axis=1))
    return np.asarray(np.concatenate([-np.expm1(-t), np.ones((len(t), 1))], axis=1) * remaining)


def assignment_probabilities(
    idata: az.InferenceData, estimates: FloatArray, estimate_var: FloatArray | None = None
) -> FloatArray:
    """Pr(c_i = k | draw) for every draw: ``draws x n_tasks x K``.

    With explicit assignments, the one-hot of the sampled c; with marginalised ones, the
    conditional π_k N(M̂_i; μ_k, σ²_k) / Σ_j π_j N(M̂_i; μ_j, σ²_j) of each draw, with
    σ²_k + V_i in place of σ²_k when the fit modelled measurement variances V
    (``estimate_var``).
    """
    if "assignment" in _group(idata, "posterior"):
        c = _stack(idata, "assignment").astype(np.int64)
        k = _group(idata, "posterior").sizes["class"]
        return np.asarray(np.eye(k)[c])
    mean, var, weights = (
        _stack(idata, "class_mean"),
        _stack(idata, "class_var"),
        class_weights(idata),
    )
    y = np.asarray(estimates, dtype=float)
    total = (
        var[:, None]
        if estimate_var is None
        else (var[:, None] + np.asarray(estimate_var, dtype=float)[None, :, None, :])
    )
    log_lik = -0.5 * np.sum(
        (y[None, :, None, :] - mean[:, None]) ** 2 / total + np.log(2 * np.pi * total),
        axis=-1,
    )
    logits = np.log(weights)[:, None, :] + log_lik
    logits -= logits.max(axis=-1, keepdims=True)
    p = np.exp(logits)
    return np.asarray(p / p.sum(axis=-1, keepdims=True))


def coassignment_matrix(probabilities: FloatArray) -> FloatArray:
    """Posterior Pr(c_i = c_j): ``n_tasks x n_tasks``, invariant to relabelling the classes."""
    return np.asarray(np.einsum("sik,sjk->ij", probabilities, probabilities) / len(probabilities))


def sample_assignments(probabilities: FloatArray, rng: np.random.Generator) -> IntArray:
    """One assignment vector per draw from Pr(c_i = k | draw): ``draws x n_tasks``."""
    cum = np.cumsum(probabilities, axis=-1)
    u = rng.random(probabilities.shape[:-1])[..., None]
    return np.minimum((u > cum).sum(axis=-1), probabilities.shape[-1] - 1)


def occupied_classes(probabilities: FloatArray, rng: np.random.Generator) -> IntArray:
    """The number of occupied classes in each draw (assignments drawn from ``probabilities``)."""
    c = sample_assignments(probabilities, rng)
    return np.array([len(np.unique(row)) for row in c], dtype=np.int64)


def label_invariant_draws(
    idata: az.InferenceData,
    estimates: FloatArray,
    rng: np.random.Generator,
    estimate_var: FloatArray | None = None,
) -> xr.Dataset:
    """The quantities whose meaning survives relabelling the classes, per chain and draw.

    ``alpha``; ``occupied_classes`` and ``coassigned`` (the indicator c_i = c_j of each task
    pair i < j, dimension ``pair``) from one assignment vector drawn per draw
    (:func:`sample_assignments`; the sampled c itself for explicit assignments). Class
    means, variances and weights are exchangeable between labels, so their R-hat across
    chains measures label switching, not convergence.
    """
    posterior = _group(idata, "posterior")
    chains, draws = posterior.sizes["chain"], posterior.sizes["draw"]
    c = sample_assignments(assignment_probabilities(idata, estimates, estimate_var), rng)
    occupied = np.array([len(np.unique(row)) for row in c], dtype=np.int64)
    i, j = np.triu_indices(c.shape[1], 1)
    return xr.Dataset(
        {
            "alpha": (("chain", "draw"), posterior["alpha"].values),
            "occupied_classes": (("chain", "draw"), occupied.reshape(chains, draws)),
            "coassigned": (
                ("chain", "draw", "pair"),
                (c[:, i] == c[:, j]).astype(float).reshape(chains, draws, -1),
            ),
        }
    )


def label_invariant_rhat(draws: xr.Dataset) -> dict[str, float]:
    """ArviZ's rank-normalised split R-hat of each quantity (its maximum over pairs).

    A quantity that takes one value in every draw of every chain has R-hat 1: the chains
    agree exactly (ArviZ returns NaN, the within-chain variance being 0). One that is
    constant within each chain but differs between chains keeps ArviZ's huge value.
    """
    out: dict[str, float] = {}
    for name, values in draws.data_vars.items():
        flat = values.values.reshape(values.sizes["chain"], values.sizes["draw"], -1)
        constant = np.all(flat == flat[:1, :1], axis=(0, 1))
        rhat = np.ones(flat.shape[-1])
        varying = ~constant
        if varying.any():
            quantity = xr.Dataset({name: (("chain", "draw", "q"), flat[..., varying])})
            rhat[varying] = az.rhat(quantity)[name].values
        out[str(name)] = float(np.max(rhat))
    return out


@dataclass(frozen=True)
class Convergence:
    """Label-invariant convergence of a multi-chain fit (:func:`convergence`).

    Attributes:
        rhat: max R-hat of ``alpha``, ``occupied_classes`` and ``coassigned``.
        ess_alpha: bulk ESS of α.
        divergences: divergent NUTS transitions after tuning.
    """

    rhat: dict[str, float]
    ess_alpha: float
    divergences: int

    def converged(self, bar: float = 1.01) -> bool:
        """Every R-hat at most ``bar`` and no divergence."""
        return max(self.rhat.values()) <= bar and self.divergences == 0


def convergence(
    idata: az.InferenceData,
    estimates: FloatArray,
    rng: np.random.Generator,
    estimate_var: FloatArray | None = None,
) -> Convergence:
    """R-hat of the label-invariant quantities, α's bulk ESS and the divergences of a fit."""
    draws = label_invariant_draws(idata, estimates, rng, estimate_var)
    stats = _group(idata, "sample_stats")
    return Convergence(
        rhat=label_invariant_rhat(draws),
        ess_alpha=float(az.ess(draws[["alpha"]])["alpha"]),
        divergences=int(stats["diverging"].sum()) if "diverging" in stats else 0,
    )


def posterior_mode(values: IntArray) -> int:
    """The most frequent value (the smallest on ties)."""
    counts = np.bincount(np.asarray(values, dtype=np.int64))
    return int(np.argmax(counts))


def natural_log_density(idata: az.InferenceData, model: pm.Model) -> FloatArray:
    """log p(Ψ, M̂) of every stored draw on the model's natural space: ``chain·draw``.

    ``model.logp(jacobian=False)`` at each draw's values (the transformed values are computed
    from the stored natural ones inside the compiled graph, compiled once per model): the
    density of Ψ itself, without the Jacobians
    of the log transforms of the sticks' hazards and the class variances, and with all of
    a draw's variables — including, for the explicit sampler, the assignments the Gibbs step
    left — from the same state.
    """
    posterior = _group(idata, "posterior")
    logp = _natural_logp(model)
    draws = [_stack(idata, rv.name).astype(rv.dtype) for rv in model.free_RVs]
    n = posterior.sizes["chain"] * posterior.sizes["draw"]
    return np.array([float(logp(*(d[i] for d in draws))) for i in range(n)])


#: The compiled log p(Ψ, M̂) of each model, on the natural space (:func:`_natural_logp`).
_NATURAL_LOGP: weakref.WeakKeyDictionary[pm.Model, Any] = weakref.WeakKeyDictionary()


def _natural_logp(model: pm.Model) -> Any:
    """``f(*natural values of model.free_RVs) -> log p`` without Jacobians, compiled once
    per model.

    The transforms to the sampler's space are part of the graph, so neither they nor the
    density are compiled again at each refit: a :class:`MixtureFitter` keeps its model and
    changes only its shared data (``pm.set_data``), which the compiled function reads.
    """
    fn = _NATURAL_LOGP.get(model)
    if fn is None:
        inputs, replace = [], {}
        for rv in model.free_RVs:
            natural = rv.type(f"{rv.name}_natural")
            transform = model.rvs_to_transforms.get(rv)
            inputs.append(natural)
            replace[model.rvs_to_values[rv]] = (
                natural if transform is None else transform.forward(natural, *rv.owner.inputs)
            )
        logp = graph_replace(model.logp(jacobian=False), replace, strict=False)
        fn = pytensorf.compile(inputs, logp)
        _NATURAL_LOGP[model] = fn
    return fn


def hpd_draw(idata: az.InferenceData, model: pm.Model | None = None) -> int:
    """The flat index of the draw with the highest posterior density (sec. 3.4's Ψ̂).

    With ``model`` (the default in the agents), the stored draws are rescored by
    :func:`natural_log_density`, log p(Ψ, M̂) on the natural space. Without it, NUTS's
    ``lp``: the density on the sampler's unconstrained space, Jacobians included, and — with
    the explicit sampler's compound step — computed before the Gibbs step moved the
    assignments, so it ranks states the chain was not in.
    """
    if model is not None:
        return int(np.argmax(natural_log_density(idata, model)))
    lp = _group(idata, "sample_stats")["lp"].values.reshape(-1)
    return int(np.argmax(lp))


def adjusted_rand_index(a: Sequence[int], b: Sequence[int]) -> float:
    """Hubert & Arabie's adjusted Rand index of two partitions (1 = identical, ~0 = chance)."""
    _, ai = np.unique(np.asarray(a), return_inverse=True)
    _, bi = np.unique(np.asarray(b), return_inverse=True)
    table = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(table, (ai, bi), 1)

    def pairs(x: FloatArray) -> float:
        return float(np.sum(x * (x - 1) / 2))

    index, rows, cols = pairs(table), pairs(table.sum(1)), pairs(table.sum(0))
    total = len(ai) * (len(ai) - 1) / 2
    expected = rows * cols / total if total else 0.0
    top = 0.5 * (rows + cols) - expected
    return 1.0 if top == 0 else float((index - expected) / top)


@dataclass(frozen=True)
class Hierarchy:
    """Ψ̂: the fixed hierarchy an agent uses inside a task (sec. 3.5).

    Attributes:
        means, variances: ``K' x D`` parameters of the occupied classes.
        counts: tasks per occupied class (the n_{-i,c} of eq. 3.1).
        alpha: the DP concentration.
        prior: G0 (the new-class candidate comes from it).
        aux_classes: 0: no new class; else a new class is a candidate, as ``new_class`` says.
        new_class: how a task's new class enters its class posterior (:meth:`candidates`):
            ``"predictive"`` (the default) — one candidate, G0's predictive moments, with
            the whole new-class weight α/(N+α); ``"auxiliary"`` — alg. 5's m =
            ``aux_classes`` classes drawn from G0, α/m/(N+α) each, drawn once per task.
    """

    means: FloatArray
    variances: FloatArray
    counts: FloatArray
    alpha: float
    prior: ClassPrior
    aux_classes: int = 3
    new_class: NewClass = "predictive"

    def candidates(self, rng: np.random.Generator) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The classes a new task may belong to: ``(means, variances, log prior weight)``.

        The occupied classes have weight n_c/(N + α) (eq. 3.1); the new class the rest,
        α/(N + α). Algorithm 5 spreads it over m auxiliary classes drawn from G0; with m
        fixed narrow draws kept for a whole task, a task unlike all of them has no candidate
        as broad as G0, and sec. 3.5's promise — "the agent performs no worse than if it used
        the prior G0" — fails. ``"predictive"`` makes the new class G0's predictive itself
        (w ~ N(m, diag(s² + E[σ²])), :meth:`uninformed`'s class), the m → ∞ limit of the
        auxiliary draws' average, so the class posterior always holds the uninformed agent's
        model with weight α/(N + α) before the task's evidence.
        """
        means, variances = self.means, self.variances
        total = self.counts.sum() + (self.alpha if self.aux_classes else 0.0)
        log_weight = np.log(self.counts / total)
        if not self.aux_classes:
            return means, variances, log_weight
        if self.new_class == "predictive":
            g0 = Hierarchy.uninformed(self.prior)
            new_mean, new_var, n_new = g0.means, g0.variances, 1
        elif self.new_class == "auxiliary":
            new_mean, new_var = self.prior.sample(self.aux_classes, rng)
            n_new = self.aux_classes
        else:
            raise ValueError(
                f"new_class must be 'predictive' or 'auxiliary', got {self.new_class!r}"
            )
        return (
            np.concatenate([means, new_mean]),
            np.concatenate([variances, new_var]),
            np.concatenate([log_weight, np.full(n_new, np.log(self.alpha / n_new / total))]),
        )

    @property
    def n_classes(self) -> int:
        return len(self.counts)

    @classmethod
    def from_draw(
        cls,
        idata: az.InferenceData,
        estimates: FloatArray,
        draw: int,
        prior: ClassPrior,
        aux_classes: int = 3,
        new_class: NewClass = "predictive",
        class_params: ClassParams = "draw",
        estimate_var: FloatArray | None = None,
    ) -> Hierarchy:
        """The occupied classes of one posterior draw; assignments argmax of that draw.

        ``class_params`` says what a class of Ψ̂ is for a new task (mean and variance per
        dimension):

        - ``"draw"`` (the default, the thesis's Ψ̂): the draw's μ_c and σ²_c plugged in.
        - ``"predictive"``: the draw's assignments and variances σ²_c, with the class mean
          integrated out. Given them, μ_cd's conditional posterior is Gaussian (prior
          N(m_d, s²_d), the n_c assigned estimates y_i ~ N(μ_cd, σ²_cd)), so a new task's M̂
          in class c is N(μ̃_cd, σ²_cd + τ²_cd) with τ²_cd = 1 / (1/s²_d + n_c/σ²_cd) and
          μ̃_cd = τ²_cd (m_d/s²_d + Σ_i y_id/σ²_cd): the new class's rule (G0's predictive)
          applied to the occupied classes.

        What the predictive adds: with two or three tasks per class the plug-in leaves out
        μ_c's uncertainty (τ² ≈ σ²/n_c), so a new task of that class looks too unlike it. In
        domain 2 the reward evidence then moves the task to the new class, and the agent
        leaves the class's goal region. The predictive lowered the first-episode cost in
        7 of 9 seeds, not in all (docs/decisions.md, "Domain 2's transfer falls short of the
        thesis's: where the cost goes").

        - ``"posterior"``: the draw's partition, each class's parameters integrated over
          the whole posterior. For every draw s, task i's class mean and second moment in
          expectation over its assignment, Σ_k Pr(c_i = k | s) μ_sk and
          Σ_k Pr(c_i = k | s)(μ²_sk + σ²_sk), averaged over the class's tasks and all
          draws: the moments of a new task's M̂ drawn beside those tasks, μ's and σ²'s
          uncertainty included. Label switching between draws and chains does not matter,
          since a class is named by its tasks. What it adds: the HPD draw is the mode of
          the joint density, where, with two or three tasks per class, the variances sit
          far below their posterior mean; its plug-in classes are too narrow for a new
          task of the class (docs/decisions.md, "Claims 3d and 3e at the thesis's
          scale").

        ``estimate_var``: the estimates' measurement variances V_i, when the fit modelled
        them; the assignments then use σ²_c + V_i, and the predictive's sums weight each
        estimate by 1/(σ²_cd + V_id). Either way a class's σ²_c is the spread of the tasks'
        parameters, which is what a new task of the class is drawn with.
        """
        if class_params not in ("predictive", "draw", "posterior"):
            raise ValueError(
                f"class_params must be 'predictive', 'draw' or 'posterior', got {class_params!r}"
            )
        every = assignment_probabilities(idata, estimates, estimate_var)
        p = every[draw]
        c = p.argmax(axis=-1)
        occupied = np.unique(c)
        mean, var = _stack(idata, "class_mean")[draw], _stack(idata, "class_var")[draw]
        mean, var = mean[occupied], var[occupied]
        if class_params == "predictive":
            y = np.asarray(estimates, dtype=float)
            noise = np.zeros_like(y) if estimate_var is None else np.asarray(estimate_var, float)
            prior_prec = 1.0 / np.asarray(prior.mean_scale, dtype=float) ** 2
            # Each member estimate weighs 1 / (σ²_cd + V_id) in μ_cd's conditional posterior.
            weight = [1.0 / (var[j] + noise[c == k]) for j, k in enumerate(occupied)]
            precision = np.array([w.sum(axis=0) for w in weight])
            sums = np.array(
                [(y[c == k] * w).sum(axis=0) for w, k in zip(weight, occupied, strict=True)]
            )
            tau2 = 1.0 / (prior_prec + precision)
            mean = tau2 * (prior_prec * np.asarray(prior.mean_loc, dtype=float) + sums)
            var = var + tau2
        elif class_params == "posterior":
            # Per draw s, task i's class parameters in expectation over its assignment;
            # a class of the HPD partition takes the moments over its tasks and all draws.
            all_mean, all_var = _stack(idata, "class_mean"), _stack(idata, "class_var")
            task_mean = np.einsum("sik,skd->sid", every, all_mean)
            task_second = np.einsum("sik,skd->sid", every, all_mean**2 + all_var)
            means, variances = [], []
            for k in occupied:
                first = task_mean[:, c == k].mean(axis=(0, 1))
                second = task_second[:, c == k].mean(axis=(0, 1))
                means.append(first)
                variances.append(second - first**2)
            mean, var = np.array(means), np.array(variances)
        return cls(
            means=mean,
            variances=var,
            counts=np.array([np.sum(c == k) for k in occupied], dtype=float),
            alpha=float(_stack(idata, "alpha")[draw]),
            prior=prior,
            aux_classes=aux_classes,
            new_class=new_class,
        )

    @classmethod
    def uninformed(cls, prior: ClassPrior) -> Hierarchy:
        """Single-task Bayesian RL: one class, G0's predictive moments, no auxiliary classes.

        w ~ N(m, diag(s² + E[σ²])) is the moment-matched predictive of G0 for a new task.
        """
        return cls(
            means=np.asarray(prior.mean_loc, dtype=float)[None],
            variances=(np.asarray(prior.mean_scale) ** 2 + prior.expected_var())[None],
            counts=np.ones(1),
            alpha=1.0,
            prior=prior,
            aux_classes=0,
        )

    @classmethod
    def pooled(cls, estimates: FloatArray, prior: ClassPrior) -> Hierarchy:
        """The naive agent of the chapter's introduction: every past task in one class.

        The class is G0's conjugate-like update with all tasks pooled: per dimension, the
        sample mean and the sample variance (floored at E[σ²] of G0 for fewer than 2 tasks).
        """
        y = np.asarray(estimates, dtype=float)
        var = y.var(axis=0, ddof=1) if len(y) > 1 else prior.expected_var()
        return cls(
            means=y.mean(axis=0)[None],
            variances=np.maximum(var, 1e-6)[None],
            counts=np.array([float(len(y))]),
            alpha=1.0,
            prior=prior,
            aux_classes=0,
        )
