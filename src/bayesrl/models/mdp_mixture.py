"""The MDP class mixture of thesis chapter 3: an infinite mixture over classes of MDPs (fig. 3.2).

Each past task i contributes its parameter estimate M̂_i (the colour weights w, and in domain 2
the goal cell) as observed data, d-separated from the task's raw observations (sec. 3.4).
The generative model, declared in PyMC:

.. math::

    \\alpha \\sim \\mathrm{Gamma}(a, b), \\quad
    v_k \\mid \\alpha \\sim \\mathrm{Beta}(1, \\alpha), \\quad
    \\pi_k = v_k \\prod_{j<k} (1 - v_j) \\quad (k < K), \\quad
    \\pi_K = \\prod_{j<K} (1 - v_j)

    \\mu_{kd} \\sim N(m_d, s_d^2), \\quad
    \\sigma^2_{kd} \\sim \\mathrm{Inv\\text{-}Gamma}(a_d, b_d), \\quad
    \\hat M_i \\mid c_i = k \\sim N(\\mu_k, \\mathrm{diag}(\\sigma^2_k))

a Dirichlet process truncated at K sticks (Ishwaran & James 2001) with G0 the product of the
class mean and variance priors. The sticks are sampled as hazards t_k = −log(1 − v_k)
(Exponential(α) given α) and the concentration α is integrated out of their prior in closed
form (:func:`collapsed_hazard_logp`; the Gamma prior is conjugate), so the sampler never
meets the funnel between α and the empty classes' sticks; α is drawn afterwards from its
exact conditional Gamma given the sticks (:func:`concentration_posterior`).
Two declarations of the assignments c_i:

- ``assignments="marginal"``: c_i summed out in closed form (a ``pm.CustomDist`` whose
  density is the K-component mixture, :func:`diagonal_mixture_logp`), all parameters
  continuous, so NUTS samples everything;
- ``assignments="explicit"``: c_i ~ Categorical(π) in the model, so ``pm.sample`` assigns
  ``CategoricalGibbsMetropolis`` to c and NUTS to the rest (a compound step, the closer
  analogue of the thesis's auxiliary-class Gibbs sampler, alg. 4–5).

Relation to the thesis's Normal-Inverse-Wishart G0. The thesis (and our task generator,
:class:`bayesrl.envs.colored_maze.MTRLTaskDistribution`) draws Σ_c ~ IW(ψI, ν) and
μ_c | Σ_c ~ N(m, Σ_c / κ). :meth:`ClassPrior.from_niw` keeps that prior's marginals:
each diagonal entry of an IW(ψI, ν) matrix in D dimensions is Inv-Gamma((ν − D + 1)/2, ψ/2),
and the class mean gets the NIW's marginal mean spread E[Σ]/κ. What differs: (1) the
covariance is diagonal (the IW's off-diagonal terms, which are small next to the diagonal for
ψI and ν = D + 3, are dropped), because a 40 × 40 covariance per class cannot be learnt from a
handful of tasks and an LKJ-Cholesky factor per class would add 780 parameters each to NUTS;
(2) mean and covariance are a priori independent instead of coupled through κ. A full
covariance would replace the Inv-Gamma variances with ``pm.LKJCholeskyCov`` per class.

This module declares; :mod:`bayesrl.inference.mdp_mixture` fits it (between tasks), and
:mod:`bayesrl.inference.task_posterior` holds the exact within-task posteriors (sec. 3.5).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pymc as pm
import pytensor.tensor as pt
from numpy.typing import NDArray
from scipy.special import gammaln

from bayesrl.utils import FloatArray, check_integer

Assignments = Literal["marginal", "explicit"]


@dataclass(frozen=True)
class ClassPrior:
    """G0 with the DP's concentration prior: everything the hierarchy believes a priori.

    Per dimension d of M̂: μ_kd ~ N(mean_loc_d, mean_scale_d²),
    σ²_kd ~ Inv-Gamma(var_shape_d, var_rate_d); α ~ Gamma(alpha_shape, alpha_rate).

    Attributes:
        mean_loc, mean_scale, var_shape, var_rate: ``D`` arrays.
        alpha_shape, alpha_rate: the Gamma prior of the concentration α.
        names: a name per dimension (the ``dim`` coordinate).
    """

    mean_loc: FloatArray
    mean_scale: FloatArray
    var_shape: FloatArray
    var_rate: FloatArray
    alpha_shape: float = 1.0
    alpha_rate: float = 1.0
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        d = np.asarray(self.mean_loc).shape
        if len(d) != 1 or d[0] == 0:
            raise ValueError(f"mean_loc must be a non-empty 1-d array, got shape {d}")
        for name in ("mean_scale", "var_shape", "var_rate"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != d or not np.all(value > 0):
                raise ValueError(f"{name} must be {d[0]} positive numbers, got {value!r}")
        for name in ("alpha_shape", "alpha_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.names and len(self.names) != d[0]:
            raise ValueError(f"names must have {d[0]} entries, got {len(self.names)}")
        if not self.names:
            object.__setattr__(self, "names", tuple(f"d{j}" for j in range(d[0])))

    @property
    def dim(self) -> int:
        return int(np.asarray(self.mean_loc).shape[0])

    @classmethod
    def from_niw(
        cls,
        dim: int,
        mean_loc: float,
        kappa: float,
        iw_scale: float,
        iw_dof: float,
        alpha_shape: float = 1.0,
        alpha_rate: float = 1.0,
        names: Sequence[str] = (),
    ) -> ClassPrior:
        """The diagonal prior with the marginals of NIW(m·1, κ, ψI, ν = D + ``iw_dof``).

        σ²_d ~ Inv-Gamma((ν − D + 1)/2, ψ/2) exactly (the IW's diagonal marginal), and the
        class-mean spread is E[σ²]/κ = ψ / ((ν − D − 1) κ).

        >>> p = ClassPrior.from_niw(4, mean_loc=-0.3, kappa=0.2, iw_scale=0.004, iw_dof=3.0)
        >>> float(p.var_shape[0]), float(p.var_rate[0]), round(float(p.mean_scale[0]) ** 2, 6)
        (2.0, 0.002, 0.01)
        """
        if not iw_dof > 1:
            raise ValueError(f"iw_dof must be > 1 so that E[Σ] exists, got {iw_dof!r}")
        shape = (iw_dof + 1.0) / 2.0
        rate = iw_scale / 2.0
        expected_var = iw_scale / (iw_dof - 1.0)
        ones = np.ones(dim)
        return cls(
            mean_loc=mean_loc * ones,
            mean_scale=np.sqrt(expected_var / kappa) * ones,
            var_shape=shape * ones,
            var_rate=rate * ones,
            alpha_shape=alpha_shape,
            alpha_rate=alpha_rate,
            names=tuple(names),
        )

    def concat(self, other: ClassPrior) -> ClassPrior:
        """Independent blocks: this prior's dimensions followed by ``other``'s."""
        return ClassPrior(
            mean_loc=np.concatenate([self.mean_loc, other.mean_loc]),
            mean_scale=np.concatenate([self.mean_scale, other.mean_scale]),
            var_shape=np.concatenate([self.var_shape, other.var_shape]),
            var_rate=np.concatenate([self.var_rate, other.var_rate]),
            alpha_shape=self.alpha_shape,
            alpha_rate=self.alpha_rate,
            names=(*self.names, *other.names),
        )

    def expected_var(self) -> FloatArray:
        """E[σ²_d] under the Inv-Gamma (finite only for shape > 1)."""
        shape = np.asarray(self.var_shape, dtype=float)
        if np.any(shape <= 1):
            raise ValueError(f"E[σ²] needs var_shape > 1, got {shape.min()}")
        return np.asarray(self.var_rate, dtype=float) / (shape - 1.0)

    def sample(self, m: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """``m`` classes from G0: means ``m x D`` and variances ``m x D`` (alg. 4, line 8)."""
        means = rng.normal(self.mean_loc, self.mean_scale, size=(m, self.dim))
        variances = np.asarray(self.var_rate) / rng.gamma(self.var_shape, size=(m, self.dim))
        return means, variances


def collapsed_hazard_logp(
    t: pt.TensorVariable, alpha_shape: float, alpha_rate: float
) -> pt.TensorVariable:
    """log p(t) of the K − 1 sticks' hazards t_k = −log(1 − v_k), α ~ Gamma(a, b) integrated out.

    Given α, v_k ~ Beta(1, α) is t_k ~ Exponential(α); the Gamma prior is conjugate, and

    .. math::

        \\log p(t) = a \\log b − \\log Γ(a) + \\log Γ(a + K − 1)
        − (a + K − 1) \\log\\Big(b + \\sum_k t_k\\Big),

    a multivariate Lomax density. On log t its tails fall exponentially both ways, where the
    log-odds of v have a polynomial upper tail (the density of v carries Π_k (1 − v_k)^(−1)).

    >>> from scipy import integrate, stats
    >>> t = np.array([0.3, 1.6])
    >>> exact = integrate.quad(
    ...     lambda a: stats.gamma(2.0, scale=0.5).pdf(a) * stats.expon(scale=1 / a).pdf(t).prod(),
    ...     0,
    ...     np.inf,
    ... )[0]
    >>> bool(np.isclose(collapsed_hazard_logp(pt.as_tensor(t), 2.0, 2.0).eval(), np.log(exact)))
    True
    """
    shape = alpha_shape + t.shape[-1]
    return (
        alpha_shape * np.log(alpha_rate)
        - gammaln(alpha_shape)
        + pt.gammaln(shape)
        - shape * pt.log(alpha_rate + pt.sum(t, axis=-1))
    )


def concentration_posterior(
    hazards: FloatArray, alpha_shape: float, alpha_rate: float
) -> tuple[FloatArray, FloatArray]:
    """The Gamma(shape, rate) of α | t for each row of stick hazards (``... x K−1``).

    Gamma(a, b) times Π_k α e^(−α t_k) is Gamma(a + K − 1, b + Σ_k t_k).
    """
    t = np.asarray(hazards, dtype=float)
    return np.full(t.shape[:-1], alpha_shape + t.shape[-1]), alpha_rate + t.sum(axis=-1)


def stick_breaking(t: pt.TensorVariable) -> pt.TensorVariable:
    """π from K − 1 stick hazards t_k = −log(1 − v_k): π_k = v_k Π_{j<k}(1 − v_j), the last
    stick the rest.

    The remainders Π_{j<k}(1 − v_j) are exp(−Σ_{j<k} t_j): formed from v, 1 − v rounds to 0
    once t exceeds about 37, and the log-likelihood of every later class becomes −∞.
    """
    remaining = pt.exp(-pt.concatenate([pt.zeros(1), pt.cumsum(t)]))
    return pt.concatenate([-pt.expm1(-t), pt.ones(1)]) * remaining


def _drop_broadcast_axes(x: pt.TensorVariable, keep: int) -> pt.TensorVariable:
    """``x`` without leading axes of static length 1 beyond its last ``keep`` axes."""
    while x.ndim > keep:
        if not x.type.broadcastable[0]:
            raise ValueError(
                f"class parameters must be shared by every task, got a leading axis of "
                f"shape {x.type.shape[0]} on a {x.ndim}-d parameter"
            )
        x = x[0]
    return x


def diagonal_mixture_logp(
    y: pt.TensorVariable,
    weights: pt.TensorVariable,
    mean: pt.TensorVariable,
    var: pt.TensorVariable,
) -> pt.TensorVariable:
    """log Σ_k π_k N(y_i; μ_k, diag(σ²_k)) per row y_i of ``y`` (``n x D`` → ``n``).

    The marginalised-assignment likelihood, with the quadratic forms of all (task, class)
    pairs as two matrix products: Σ_d (y_id − μ_kd)²/σ²_kd = y²·(1/σ²_k) − 2y·(μ_k/σ²_k) +
    Σ_d μ²_kd/σ²_kd. The class parameters are shared by every row; ``pm.CustomDist`` passes
    them with leading broadcast axes of length 1, which are dropped. ``pm.Mixture`` over
    ``pm.MvNormal`` components with diagonal Cholesky factors gives the same density but
    solves a D × D triangular system per pair, far slower under NUTS (docs/decisions.md).
    """
    weights = pt.as_tensor_variable(weights)
    mean = pt.as_tensor_variable(mean)
    var = pt.as_tensor_variable(var)
    weights, mean, var = (
        _drop_broadcast_axes(x, keep) for x, keep in ((weights, 1), (mean, 2), (var, 2))
    )
    prec = 1.0 / var
    quad = pt.dot(y**2, prec.T) - 2.0 * pt.dot(y, (mean * prec).T) + pt.sum(mean**2 * prec, axis=-1)
    comp = -0.5 * (quad + pt.sum(pt.log(2.0 * np.pi * var), axis=-1))
    return pt.logsumexp(pt.log(weights) + comp, axis=-1)


def measured_mixture_logp(
    y: pt.TensorVariable,
    weights: pt.TensorVariable,
    mean: pt.TensorVariable,
    var: pt.TensorVariable,
    noise: pt.TensorVariable,
) -> pt.TensorVariable:
    """log Σ_k π_k N(y_i; μ_k, diag(σ²_k + V_i)) per row y_i of ``y`` (``n x D`` → ``n``).

    :func:`diagonal_mixture_logp` with a known measurement variance V_i (``noise``, ``n x D``)
    of each task's estimate added to every class's variance: the quadratic forms are taken
    over the ``n x K x D`` broadcast, since σ²_k + V_i no longer factors into a product of a
    task term and a class term. With V = 0 the density is :func:`diagonal_mixture_logp`'s.
    """
    weights, mean, var = (
        _drop_broadcast_axes(pt.as_tensor_variable(x), keep)
        for x, keep in ((weights, 1), (mean, 2), (var, 2))
    )
    noise = pt.as_tensor_variable(noise)
    total = var[None, :, :] + noise[:, None, :]
    quad = pt.sum((y[:, None, :] - mean[None]) ** 2 / total, axis=-1)
    comp = -0.5 * (quad + pt.sum(pt.log(2.0 * np.pi * total), axis=-1))
    return pt.logsumexp(pt.log(weights) + comp, axis=-1)


def build_mdp_mixture(
    estimates: NDArray[np.float64],
    prior: ClassPrior,
    truncation: int = 10,
    assignments: Assignments = "marginal",
    estimate_var: NDArray[np.float64] | None = None,
) -> pm.Model:
    """The truncated-DP mixture of fig. 3.2 over the task estimates M̂ (``n_tasks x D``).

    ``estimates`` enters as ``pm.Data("estimates")``: :func:`pymc.set_data` with new
    ``task`` coords refits on more tasks without rebuilding the graph (the compiled C code is
    then reused from PyTensor's cache).

    ``estimate_var`` (``n_tasks x D``, optional) declares each estimate's measurement
    variance V_i: M̂_i | c_i = k ~ N(μ_k, diag(σ²_k + V_i)), so σ²_k is the spread of the
    tasks' true parameters about their class mean, not of their noisy estimates (a
    measurement-error model; the thesis plugs the estimates in as exact data). It enters as
    ``pm.Data("estimate_var")``, refitted with the estimates; ``None`` declares the
    thesis's model, in which the estimates are exact.

    >>> prior = ClassPrior.from_niw(2, mean_loc=0.0, kappa=1.0, iw_scale=1.0, iw_dof=3.0)
    >>> model = build_mdp_mixture(np.zeros((3, 2)), prior, truncation=4)
    >>> sorted(model.named_vars_to_dims["class_mean"])
    ['class', 'dim']
    >>> [v.name for v in model.free_RVs]
    ['stick_hazard', 'class_mean', 'class_var']
    """
    estimates = np.asarray(estimates, dtype=float)
    if estimates.ndim != 2 or estimates.shape[1] != prior.dim:
        raise ValueError(
            f"estimates must be n_tasks x {prior.dim} (the prior's dimension), "
            f"got shape {estimates.shape}"
        )
    if not np.all(np.isfinite(estimates)):
        raise ValueError("estimates must be finite")
    if estimate_var is not None:
        estimate_var = np.asarray(estimate_var, dtype=float)
        if estimate_var.shape != estimates.shape:
            raise ValueError(
                f"estimate_var must have the estimates' shape {estimates.shape}, "
                f"got {estimate_var.shape}"
            )
        if not np.all(np.isfinite(estimate_var) & (estimate_var >= 0)):
            raise ValueError(
                "estimate_var must be finite and non-negative (a variance per estimate), "
                f"got range [{estimate_var.min()}, {estimate_var.max()}]"
            )
    check_integer("truncation", truncation, 2)
    if assignments not in ("marginal", "explicit"):
        raise ValueError(f"assignments must be 'marginal' or 'explicit', got {assignments!r}")
    coords = {
        "task": np.arange(len(estimates)),
        "class": np.arange(truncation),
        "break": np.arange(truncation - 1),
        "dim": list(prior.names),
    }
    with pm.Model(coords=coords) as model:
        data = pm.Data("estimates", estimates, dims=("task", "dim"))
        # Exponential(1) for the log transform; the potential swaps its −Σt for eq. p(t).
        t = pm.Exponential("stick_hazard", 1.0, dims="break")
        pm.Potential(
            "stick_prior", collapsed_hazard_logp(t, prior.alpha_shape, prior.alpha_rate) + t.sum()
        )
        pm.Deterministic("stick", -pt.expm1(-t), dims="break")
        weights = pm.Deterministic("weights", stick_breaking(t), dims="class")
        mean = pm.Normal(
            "class_mean", mu=prior.mean_loc, sigma=prior.mean_scale, dims=("class", "dim")
        )
        var = pm.InverseGamma(
            "class_var", alpha=prior.var_shape, beta=prior.var_rate, dims=("class", "dim")
        )
        noise = (
            None
            if estimate_var is None
            else pm.Data("estimate_var", estimate_var, dims=("task", "dim"))
        )
        if assignments == "marginal":
            # The thesis's model, or with V_i the measured mixture: one more per-task input.
            extra = () if noise is None else (noise,)
            pm.CustomDist(
                "observed_estimates",
                weights,
                mean,
                var,
                *extra,
                logp=diagonal_mixture_logp if noise is None else measured_mixture_logp,
                signature="(k),(k,d),(k,d)" + ",(d)" * len(extra) + "->(d)",
                observed=data,
                dims=("task", "dim"),
            )
        else:
            c = pm.Categorical("assignment", p=weights, dims="task")
            total_var = var[c] if noise is None else var[c] + noise
            pm.Normal(
                "observed_estimates",
                mu=mean[c],
                sigma=pt.sqrt(total_var),
                observed=data,
                dims=("task", "dim"),
            )
    return model
