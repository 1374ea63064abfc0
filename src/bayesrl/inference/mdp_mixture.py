"""Fitting the MDP class mixture of ch. 3 between tasks (alg. 3, line 10; sec. 3.4).

:class:`MixtureFitter` samples Pr(Ψ | M̂_1..M̂_i) with ``pm.sample`` on the model of
:mod:`bayesrl.models.mdp_mixture`, built once and refitted on a growing set of tasks through
``pm.set_data``. The chain starts from a partition of the tasks cut from an average-linkage
dendrogram where G0 finds two tasks equally likely to share a class or not
(:func:`initial_partition`): a chain can stay in the mode it starts in (moving a class's
members at once is a rare event for either sampler), so the start decides which mode is
explored first (docs/decisions.md). The returned Ψ̂ is the draw of highest posterior
density (sec. 3.4, :func:`hpd_draw`), reduced to its occupied classes (:class:`Hierarchy`).
Summaries are label-invariant (:func:`coassignment_matrix`, :func:`occupied_classes`).

The exact within-task posteriors given the fitted hierarchy are in
:mod:`bayesrl.inference.task_posterior`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import arviz as az
import numpy as np
import pymc as pm
from scipy.cluster.hierarchy import fcluster, linkage

from bayesrl.models.mdp_mixture import Assignments, ClassPrior, build_mdp_mixture
from bayesrl.utils import FloatArray, IntArray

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
    estimates: FloatArray, labels: IntArray, prior: ClassPrior, truncation: int
) -> dict[str, FloatArray]:
    """The chain's start: occupied classes at their tasks' means, the rest at G0's means.

    Stick fractions give each occupied class its share of the tasks; variances start at
    E[σ²] of G0 (a single task per class carries no variance information).
    """
    dim = prior.dim
    mean = np.tile(np.asarray(prior.mean_loc, dtype=float), (truncation, 1))
    var = np.tile(prior.expected_var(), (truncation, 1))
    counts = np.bincount(labels, minlength=truncation).astype(float)
    for k in np.unique(labels):
        mean[k] = estimates[labels == k].mean(axis=0)
    share = (counts + 0.5) / (counts + 0.5).sum()
    remaining = 1.0 - np.concatenate([[0.0], np.cumsum(share)[:-1]])
    stick = np.clip(share[:-1] / remaining[:-1], 1e-3, 1 - 1e-3)
    assert mean.shape == (truncation, dim)
    return {"class_mean": mean, "class_var": var, "stick": stick, "alpha": np.array(1.0)}


@dataclass
class MixtureFitter:
    """The DP mixture built once, refitted on each new set of task estimates (alg. 3, line 10).

    Args:
        prior: G0 and the concentration prior.
        truncation: K sticks of the truncated DP.
        assignments: "explicit" (``CategoricalGibbsMetropolis`` on c, NUTS on the rest; the
            default, for its higher ESS per second, see docs/decisions.md) or "marginal"
            (NUTS on the summed-out mixture: compiled once, and its per-draw assignment
            probabilities give a Rao-Blackwellised co-assignment matrix).
        draws, tune, chains: ``pm.sample``'s budget.
        target_accept: NUTS's target acceptance.
    """

    prior: ClassPrior
    truncation: int = 10
    assignments: Assignments = "explicit"
    draws: int = 300
    tune: int = 300
    chains: int = 1
    target_accept: float = 0.8
    model: pm.Model | None = field(default=None, init=False, repr=False)
    last_wall_time: float = field(default=float("nan"), init=False)
    _step: Any = field(default=None, init=False, repr=False)

    def fit(self, estimates: FloatArray, seed: int, progressbar: bool = False) -> az.InferenceData:
        """Sample Pr(Ψ | M̂); returns ArviZ InferenceData (``posterior``, ``sample_stats``).

        The marginalised model's NUTS step is built (its logp and gradient compiled) on the
        first call and reused afterwards: the task estimates are shared data, so a refit on
        more tasks costs only sampling. The explicit model's Gibbs step is shaped by the
        number of tasks, so ``pm.sample`` assigns and compiles its compound step each call.
        The deterministic π is not traced (no per-draw function to compile); it is recomputed
        from the sticks by :func:`class_weights`.
        """
        estimates = np.asarray(estimates, dtype=float)
        if estimates.ndim != 2 or len(estimates) == 0:
            raise ValueError(
                f"estimates must be a non-empty n_tasks x D array, got shape {estimates.shape}"
            )
        if self.model is None:
            self.model = build_mdp_mixture(estimates, self.prior, self.truncation, self.assignments)
        else:
            pm.set_data(
                {"estimates": estimates},
                model=self.model,
                coords={"task": np.arange(len(estimates))},
            )
        labels = initial_partition(estimates, self.prior, self.truncation)
        init: dict[str, Any] = initial_values(estimates, labels, self.prior, self.truncation)
        if self.assignments == "explicit":
            init["assignment"] = labels
        start = time.perf_counter()
        names = ["alpha", "stick", "class_mean", "class_var"]
        with self.model:
            if self.assignments == "marginal" and self._step is None:
                self._step = pm.NUTS(target_accept=self.target_accept)
            step = self._step if self.assignments == "marginal" else None
            idata = pm.sample(
                step=step,
                var_names=[*names, "assignment"] if self.assignments == "explicit" else names,
                draws=self.draws,
                tune=self.tune,
                chains=self.chains,
                cores=1,
                init="adapt_diag",
                initvals=init,
                random_seed=seed,
                progressbar=progressbar,
                compute_convergence_checks=False,
                **({} if step is not None else {"target_accept": self.target_accept}),
            )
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
    """π of every draw from its stick fractions (the model's stick-breaking): ``draws x K``."""
    v = _stack(idata, "stick")
    remaining = np.concatenate([np.ones((len(v), 1)), np.cumprod(1.0 - v, axis=1)], axis=1)
    return np.asarray(np.concatenate([v, np.ones((len(v), 1))], axis=1) * remaining)


def assignment_probabilities(idata: az.InferenceData, estimates: FloatArray) -> FloatArray:
    """Pr(c_i = k | draw) for every draw: ``draws x n_tasks x K``.

    With explicit assignments, the one-hot of the sampled c; with marginalised ones, the
    conditional π_k N(M̂_i; μ_k, σ²_k) / Σ_j π_j N(M̂_i; μ_j, σ²_j) of each draw.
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
    log_lik = -0.5 * np.sum(
        (y[None, :, None, :] - mean[:, None]) ** 2 / var[:, None]
        + np.log(2 * np.pi * var[:, None]),
        axis=-1,
    )
    logits = np.log(weights)[:, None, :] + log_lik
    logits -= logits.max(axis=-1, keepdims=True)
    p = np.exp(logits)
    return np.asarray(p / p.sum(axis=-1, keepdims=True))


def coassignment_matrix(probabilities: FloatArray) -> FloatArray:
    """Posterior Pr(c_i = c_j): ``n_tasks x n_tasks``, invariant to relabelling the classes."""
    return np.asarray(np.einsum("sik,sjk->ij", probabilities, probabilities) / len(probabilities))


def occupied_classes(probabilities: FloatArray, rng: np.random.Generator) -> IntArray:
    """The number of occupied classes in each draw (assignments drawn from ``probabilities``)."""
    cum = np.cumsum(probabilities, axis=-1)
    u = rng.random(probabilities.shape[:2])[..., None]
    c = np.minimum((u > cum).sum(axis=-1), probabilities.shape[-1] - 1)
    return np.array([len(np.unique(row)) for row in c], dtype=np.int64)


def posterior_mode(values: IntArray) -> int:
    """The most frequent value (the smallest on ties)."""
    counts = np.bincount(np.asarray(values, dtype=np.int64))
    return int(np.argmax(counts))


def hpd_draw(idata: az.InferenceData) -> int:
    """The flat index of the draw with the highest model log density (sec. 3.4's Ψ̂).

    The density is NUTS's ``lp``: log p(Ψ, M̂) on the sampler's unconstrained space (with
    the transforms' Jacobians) — the density the chain actually explores.
    """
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
        prior: G0 (auxiliary classes are drawn from it).
        aux_classes: m, the number of auxiliary classes of alg. 5 (0: none).
    """

    means: FloatArray
    variances: FloatArray
    counts: FloatArray
    alpha: float
    prior: ClassPrior
    aux_classes: int = 3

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
    ) -> Hierarchy:
        """The occupied classes of one posterior draw; assignments argmax of that draw."""
        p = assignment_probabilities(idata, estimates)[draw]
        c = p.argmax(axis=-1)
        occupied = np.unique(c)
        mean, var = _stack(idata, "class_mean")[draw], _stack(idata, "class_var")[draw]
        return cls(
            means=mean[occupied],
            variances=var[occupied],
            counts=np.array([np.sum(c == k) for k in occupied], dtype=float),
            alpha=float(_stack(idata, "alpha")[draw]),
            prior=prior,
            aux_classes=aux_classes,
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
