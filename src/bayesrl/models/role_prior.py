"""The role DP prior of thesis chapter 4: role-based log-linear policies for a team of units.

A team of U units acts through the pseudo-independent log-linear policy of eq. 4.1–4.2,

.. math::

    P(A \\mid s) = \\prod_u \\frac{\\exp(\\theta_{c_u} \\cdot g(s, a_u, A_{1..u-1}))}
                              {\\sum_{a'} \\exp(\\theta_{c_u} \\cdot g(s, a', A_{1..u-1}))},

where unit u plays role c_u and every unit of a role shares the role's parameters θ_j. The
artificial distribution sampled by Bayesian Policy Search (eq. 4.6) is

.. math::

    q(\\theta, c, \\phi) \\propto \\hat U(\\theta_c)\\,
        \\prod_j G_0(\\theta_j)\\, \\prod_u P(c_u \\mid c_{-u}, \\phi), \\qquad
    G_0 = N(0, \\sigma^2 I),

with the kernel-weighted CRP conditionals of eq. 4.7–4.9 as the pseudo-likelihood of the
assignments (:func:`kernel_crp_log_prob`) and the importance-sampled expected return Û as a
``pm.Potential`` (:func:`log_importance_return`). :func:`build_role_prior` declares it in
PyMC; :mod:`bayesrl.inference.role_prior` turns stored battles into :class:`RoleData` and
samples it with a compound step.

Choices where the thesis is silent (each recorded in ``docs/decisions.md``):

- **Truncation.** The DP is truncated at ``max_roles`` role slots. Slots no unit occupies
  keep parameters distributed by G0 (their only factor in q), so at every Gibbs sweep they
  are fresh prior roles: they stand in for the m auxiliary roles of algorithm 8. An empty
  slot's share of the "new role" mass α is α / (number of empty slots), as in Neal's (2000)
  algorithm 8 with m auxiliary components.
- **The assignment prior.** ∏_u P(c_u | c_{-u}, φ) is a product of the conditionals of
  eq. 4.8–4.10, used as one joint pseudo-likelihood (the thesis uses it so for φ's
  Metropolis step). Gibbs sampling c_u then conditions on the whole product, which is a
  valid MCMC target; updating c_u from its own conditional alone, as algorithm 8 reads, is
  not a Gibbs sampler of any joint when the kernel-weighted conditionals are incompatible.
- **Unit features** are standardised (pooled mean and standard deviation over the current
  and transferred units) before the kernel of eq. 4.9, and log φ_d ~ N(0, 1).
- **Û.** Returns are shifted and scaled into (0, 1] with the map's guaranteed return bounds,
  ``u_i = (R_i − low) / (high − low)``, so Û is positive and, because the probability of a
  discrete trajectory is at most one, bounded (eq. 4.4 needs both). See
  :func:`log_importance_return` for the estimator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pymc as pm
import pytensor
import pytensor.tensor as pt
from numpy.typing import NDArray
from pytensor.gradient import disconnected_grad
from scipy.special import logsumexp

from bayesrl.utils import FloatArray, IntArray, check_choice, check_integer, check_positive

Structure = Literal["dp", "independent", "single"]
Estimator = Literal["ordinary", "weighted"]


@dataclass(frozen=True)
class RoleData:
    """What the artificial distribution of eq. 4.6 needs from the stored trajectories.

    The trajectories' decisions are flattened: one row per (episode, epoch, unit) at which a
    living unit chose an action. With R rows, A candidate actions, F action features and E
    episodes:

    Attributes:
        features: ``R x A x F`` action features g(s, a, A_{1..u−1}) of every candidate action,
            with the earlier units' actual choices.
        mask: ``R x A`` valid actions (invalid ones get probability zero).
        actions: ``R`` chosen actions.
        unit: ``R`` unit index of each decision, in ``[0, U)``.
        episode: ``R`` episode index of each decision, in ``[0, E)``.
        log_behaviour: ``E`` log-density of each episode's actions under the behaviour
            distribution it was drawn from (for several behaviour policies: their mixture,
            :func:`mixture_log_density`).
        utility: ``E`` shifted returns u_i in (0, 1].
        unit_features: ``U x D`` raw unit features f_u (sec. 4.3).
    """

    features: NDArray[np.float32]
    mask: NDArray[np.bool_]
    actions: IntArray
    unit: IntArray
    episode: IntArray
    log_behaviour: FloatArray
    utility: FloatArray
    unit_features: FloatArray

    def __post_init__(self) -> None:
        if self.features.ndim != 3:
            raise ValueError(f"features must be R x A x F, got shape {self.features.shape}")
        rows, n_actions, _ = self.features.shape
        for name in ("actions", "unit", "episode"):
            if getattr(self, name).shape != (rows,):
                raise ValueError(
                    f"{name} must have shape ({rows},) like the features' rows, "
                    f"got {getattr(self, name).shape}"
                )
        if self.mask.shape != (rows, n_actions):
            raise ValueError(f"mask must have shape {(rows, n_actions)}, got {self.mask.shape}")
        if self.unit_features.ndim != 2:
            raise ValueError(f"unit_features must be U x D, got {self.unit_features.shape}")
        n_units = self.unit_features.shape[0]
        if rows and (self.unit.min() < 0 or self.unit.max() >= n_units):
            raise ValueError(f"unit indices must lie in [0, {n_units}), the rows of unit_features")
        n_episodes = self.utility.shape[0]
        if self.log_behaviour.shape != (n_episodes,):
            raise ValueError(
                f"log_behaviour must have shape ({n_episodes},) like utility, "
                f"got {self.log_behaviour.shape}"
            )
        if rows and (self.episode.min() < 0 or self.episode.max() >= n_episodes):
            raise ValueError(f"episode indices must lie in [0, {n_episodes})")
        if not np.all((self.utility > 0) & (self.utility <= 1)):
            raise ValueError(
                "utility must lie in (0, 1] (returns shifted by the return bounds), got range "
                f"[{self.utility.min()}, {self.utility.max()}]"
            )
        chosen = self.mask[np.arange(rows), self.actions] if rows else np.ones(0, bool)
        if not np.all(chosen):
            raise ValueError(f"{int((~chosen).sum())} chosen actions are masked as invalid")

    @property
    def n_units(self) -> int:
        return int(self.unit_features.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(self.utility.shape[0])

    @property
    def n_action_features(self) -> int:
        return int(self.features.shape[2])


@dataclass(frozen=True)
class TransferredRoles:
    """Roles carried over from earlier tasks (sec. 4.4).

    Attributes:
        theta: ``J0 x F`` parameters of the transferred roles.
        unit_features: ``U0 x D`` raw features of the earlier tasks' units.
        assignments: ``U0`` their roles, in ``[0, J0)``; never resampled.
        frozen: keep θ of the transferred roles fixed (the default reading of "we fix the
            set of previously identified roles"); if false they are sampled too, with prior
            N(θ_source, σ²I) in place of G0.
    """

    theta: FloatArray
    unit_features: FloatArray
    assignments: IntArray
    frozen: bool = True

    def __post_init__(self) -> None:
        if self.theta.ndim != 2:
            raise ValueError(f"theta must be J0 x F, got shape {self.theta.shape}")
        if self.unit_features.ndim != 2 or self.unit_features.shape[0] != len(self.assignments):
            raise ValueError(
                f"unit_features ({self.unit_features.shape}) must have one row per assignment "
                f"({len(self.assignments)})"
            )
        if len(self.assignments) and (
            self.assignments.min() < 0 or self.assignments.max() >= self.theta.shape[0]
        ):
            raise ValueError(f"assignments must lie in [0, {self.theta.shape[0]}), the roles")

    @property
    def n_roles(self) -> int:
        return int(self.theta.shape[0])


def _masked_logits(features: Any, mask: Any, theta_rows: Any, xp: Any) -> Any:
    logits = xp.sum(features * theta_rows[:, None, :], axis=-1)
    return xp.where(mask, logits, -np.inf)


def decision_log_probs(
    theta_units: FloatArray,
    features: NDArray[np.floating[Any]],
    mask: NDArray[np.bool_],
    actions: IntArray,
    unit: IntArray,
) -> FloatArray:
    """log P_u(a_u | s, A_{1..u−1}) of each decision (eq. 4.2), in numpy.

    Args:
        theta_units: ``U x F`` parameters of each unit (θ_{c_u}).
        features, mask, actions, unit: as in :class:`RoleData` (``R x A x F``, ``R x A``,
            ``R``, ``R``).

    Returns:
        ``R`` log-probabilities.
    """
    logits = _masked_logits(features.astype(np.float64), mask, theta_units[unit], np)
    lse = logsumexp(logits, axis=1)
    return np.asarray(logits[np.arange(len(actions)), actions] - lse, dtype=float)


def episode_log_probs(theta_units: FloatArray, data: RoleData) -> FloatArray:
    """log P(ξ_i | θ) of each stored episode: the sum of its decisions' log-probabilities."""
    per_row = decision_log_probs(theta_units, data.features, data.mask, data.actions, data.unit)
    return np.bincount(data.episode, weights=per_row, minlength=data.n_episodes).astype(float)


def mixture_log_density(log_densities: FloatArray, counts: Sequence[int]) -> FloatArray:
    """log Σ_k (n_k / n) P(ξ_i | θ_k): the balance-heuristic behaviour density.

    When the trajectories come from K behaviour policies θ_k (n_k episodes each), the
    importance weight of any trajectory against their mixture is bounded where any of them
    is likely (Veach & Guibas 1995; the multiple-policy estimator of Shelton 2001).

    Args:
        log_densities: ``E x K`` log P(ξ_i | θ_k).
        counts: ``K`` episodes drawn from each policy.

    Returns:
        ``E`` log mixture densities.
    """
    counts_arr = np.asarray(counts, dtype=float)
    if log_densities.ndim != 2 or log_densities.shape[1] != len(counts_arr):
        raise ValueError(
            f"log_densities must be E x K with K = len(counts) = {len(counts_arr)}, "
            f"got shape {log_densities.shape}"
        )
    if np.any(counts_arr <= 0):
        raise ValueError(f"counts must be positive, got {list(counts)}")
    return np.asarray(logsumexp(log_densities + np.log(counts_arr / counts_arr.sum()), axis=1))


def log_importance_return(
    log_target: Any, log_behaviour: Any, utility: Any, estimator: Estimator = "ordinary"
) -> Any:
    """log Û(θ), the importance-sampled expected (shifted) return (sec. 4.2).

    With weights w_i = P(ξ_i | θ) / q_i against the behaviour density q_i:

    - ``"ordinary"``: Û = (1/E) Σ_i w_i u_i, unbiased for E_θ[u]. A policy unlike every
      behaviour policy gets Û → 0: no evidence that it is good.
    - ``"weighted"``: Û = Σ_i w_i u_i / Σ_i w_i (Shelton 2001's normalised estimator), a
      weighted average of the observed u_i whatever θ is, so it cannot tell a policy far
      from the data from the best behaviour policy.

    Works on numpy arrays and PyTensor variables alike.

    Args:
        log_target: ``E`` log P(ξ_i | θ).
        log_behaviour: ``E`` log q_i.
        utility: ``E`` shifted returns u_i in (0, 1].
        estimator: ``"ordinary"`` or ``"weighted"``.
    """
    check_choice("estimator", estimator, ("ordinary", "weighted"))
    if isinstance(log_target, np.ndarray):
        log_w = log_target - log_behaviour
        top = logsumexp(log_w + np.log(utility))
        bottom = logsumexp(log_w) if estimator == "weighted" else np.log(len(log_w))
        return top - bottom
    log_w = log_target - log_behaviour
    top = pt.logsumexp(log_w + pt.log(utility))
    if estimator == "weighted":
        return top - pt.logsumexp(log_w)
    return top - pt.log(pt.cast(log_w.shape[0], "float64"))


def standardise(unit_features: FloatArray) -> FloatArray:
    """Unit features centred and scaled per column (constant columns scaled by one)."""
    scale = unit_features.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    return np.asarray((unit_features - unit_features.mean(axis=0)) / scale)


def kernel_crp_log_prob(
    assignments: Any,
    unit_features: FloatArray,
    log_kernel_width: Any,
    alpha: float,
    n_roles: int,
    fixed_features: FloatArray | None = None,
    fixed_assignments: IntArray | None = None,
) -> Any:
    """Σ_u log P(c_u | c_{−u}, φ, α): the kernel-weighted CRP conditionals, eq. 4.7–4.9.

    For unit u and role j occupied by some other unit,

    .. math::

        P(c_u = j) = \\frac{n_{-u,j}}{n - 1 + \\alpha}, \\quad
        n_{-u,j} = (n-1) \\frac{\\sum_{u' \\ne u} K_\\phi(f_u, f_{u'}) \\delta(c_{u'} = j)}
                              {\\sum_{u' \\ne u} K_\\phi(f_u, f_{u'})}, \\quad
        K_\\phi(f, f') = \\exp\\Big(-\\tfrac12 \\sum_d (f_d - f'_d)^2 / \\phi_d^2\\Big),

    and each of the m role slots that no other unit occupies gets α / (m (n − 1 + α)). The
    n units are the current task's U units plus the transferred units of earlier tasks (fixed
    assignments, which count in n_{−u,j} but contribute no factor). Computed in log space so
    narrow kernels cannot underflow. Works on numpy arrays and PyTensor variables.

    Args:
        assignments: ``U`` roles c_u of the current units, in ``[0, n_roles)``.
        unit_features: ``U x D`` standardised features of the current units.
        log_kernel_width: ``D`` log φ_d.
        alpha: DP concentration α > 0.
        n_roles: role slots J (the truncation).
        fixed_features: ``U0 x D`` standardised features of transferred units.
        fixed_assignments: ``U0`` their roles.
    """
    check_positive("alpha", alpha)
    check_integer("n_roles", n_roles, minimum=1)
    numpy_mode = isinstance(assignments, np.ndarray) and isinstance(log_kernel_width, np.ndarray)
    xp: Any = np if numpy_mode else pt
    eq = np.equal if numpy_mode else pt.eq
    n_cur = unit_features.shape[0]
    if fixed_features is None or fixed_assignments is None or len(fixed_assignments) == 0:
        all_features = unit_features
        all_assign = assignments
    else:
        all_features = np.concatenate([unit_features, fixed_features])
        all_assign = xp.concatenate([assignments, np.asarray(fixed_assignments)])
    n = all_features.shape[0]
    diff = unit_features[:, None, :] - all_features[None, :, :]  # U x N x D
    width = xp.exp(log_kernel_width)
    log_k = -0.5 * xp.sum((diff / width) ** 2, axis=-1)  # U x N
    self_pair = np.eye(n_cur, n, dtype=bool)
    log_k = xp.where(self_pair, -np.inf, log_k)
    one_hot = eq(all_assign[:, None], np.arange(n_roles)[None, :])  # N x J
    own = eq(assignments[:, None], np.arange(n_roles)[None, :])  # U x J
    counts_others = xp.sum(one_hot, axis=0)[None, :] - own  # U x J
    occupied = counts_others > 0
    lse = logsumexp if numpy_mode else pt.logsumexp
    log_in_role = lse(
        log_k[:, :, None] + xp.where(one_hot, 0.0, -np.inf)[None, :, :], axis=1
    )  # U x J
    log_total = lse(log_k, axis=1)[:, None]  # U x 1
    n_empty = xp.sum(~occupied, axis=1, keepdims=True)
    if n == 1:
        log_weight = xp.zeros((n_cur, n_roles)) + np.log(alpha / n_roles)
    else:
        log_existing = np.log(n - 1) + log_in_role - log_total
        log_new = np.log(alpha) - xp.log(xp.maximum(n_empty, 1))
        log_weight = xp.where(occupied, log_existing, log_new)
    log_norm = lse(log_weight, axis=1)
    chosen = xp.sum(xp.where(own, log_weight, 0.0), axis=1)
    return xp.sum(chosen - log_norm)


def _pt_episode_log_probs(theta_units: Any, data: RoleData) -> Any:
    """``E`` log P(ξ_i | θ) as a PyTensor graph of the ``U x F`` unit parameters.

    Written for speed of the logp and its gradient, the inner loop of NUTS and of the Gibbs
    sweeps: the chosen-action term is Σ_u θ_u · S_iu with S_iu the constant sum of unit u's
    chosen features in episode i, and the normaliser is one matrix-vector product per unit
    over that unit's rows (memory-bound, so each feature is read once per evaluation). The
    running max of the log-sum-exp is a constant of the gradient (it cancels exactly).
    The data enter as shared variables, not constants: PyTensor keys its compiled C modules
    by the graph's constants, so constant data would compile and cache new modules,
    megabytes each, for every new set of battles.
    """
    rows, n_actions, n_feat = data.features.shape
    chosen = data.features[np.arange(rows), data.actions].astype(np.float64)
    sums = np.zeros((data.n_episodes, data.n_units, n_feat))
    np.add.at(sums, (data.episode, data.unit), chosen)
    log_norms, episodes = [], []
    for u in range(data.n_units):
        idx = np.flatnonzero(data.unit == u)
        if idx.size == 0:
            continue
        # Shared, not constant: graph rewrites would otherwise hash and fold megabytes of
        # constants at every compilation (three per fit, one per step method).
        flat = pytensor.shared(data.features[idx].astype(np.float64).reshape(-1, n_feat))
        logits = pt.dot(flat, theta_units[u]).reshape((idx.size, n_actions))
        # Invalid actions' features are arbitrary: they must not set the running max.
        logits = pt.where(pytensor.shared(data.mask[idx]), logits, -np.inf)
        top = disconnected_grad(pt.max(logits, axis=1, keepdims=True))
        total = pt.sum(pt.exp(logits - top), axis=1)
        log_norms.append(pt.log(total) + top[:, 0])
        episodes.append(data.episode[idx])
    chosen_term = pt.sum(pytensor.shared(sums) * theta_units[None], axis=(1, 2))
    if not log_norms:
        return chosen_term
    per_episode = pt.zeros(data.n_episodes)[pytensor.shared(np.concatenate(episodes))].inc(
        pt.concatenate(log_norms)
    )
    return chosen_term - per_episode


def fixed_assignments(structure: Structure, n_units: int) -> IntArray:
    """The assignments of the fixed-structure baselines: ``"independent"`` (unit u plays
    role u) or ``"single"`` (every unit plays role 0)."""
    if structure == "independent":
        return np.arange(n_units)
    if structure == "single":
        return np.zeros(n_units, dtype=int)
    raise ValueError(
        f"structure {structure!r} has no fixed assignments; expected independent/single"
    )


def build_role_prior(
    data: RoleData,
    *,
    max_roles: int = 8,
    sigma: float = 3.0,
    alpha: float = 1.0,
    structure: Structure = "dp",
    estimator: Estimator = "ordinary",
    transferred: TransferredRoles | None = None,
    action_feature_names: Sequence[str] | None = None,
    unit_feature_names: Sequence[str] | None = None,
    unit_names: Sequence[str] | None = None,
) -> pm.Model:
    """The artificial distribution q(θ, c, φ) of eq. 4.6 as a PyMC model.

    Variables (dims in brackets): ``theta`` [role, action_feature] (with transferred frozen
    roles: ``theta_new`` [new_role, action_feature] is the free part and ``theta`` a
    deterministic), ``assignment`` [unit] (``structure="dp"`` only), ``log_kernel_width``
    [unit_feature] (dp only), the deterministic ``log_expected_return`` = log Û, and the
    potentials ``role_assignment`` (eq. 4.7–4.9) and ``expected_return`` (log Û).

    Args:
        data: the stored decisions (:class:`RoleData`).
        max_roles: role slots of the current task (the truncation); with ``"independent"``
            the number of units is used instead, with ``"single"`` one.
        sigma: standard deviation of G0 = N(0, σ²I).
        alpha: DP concentration α.
        structure: ``"dp"`` (roles and assignments sampled), ``"independent"`` (every unit
            its own role) or ``"single"`` (one role for all); the latter two are the thesis's
            BPS-Independent and BPS-Single baselines.
        estimator: Û estimator, see :func:`log_importance_return`.
        transferred: roles from earlier tasks (sec. 4.4); dp only.
        action_feature_names, unit_feature_names, unit_names: coordinate labels.
    """
    check_choice("structure", structure, ("dp", "independent", "single"))
    check_positive("sigma", sigma)
    check_positive("alpha", alpha)
    check_integer("max_roles", max_roles, minimum=1)
    if transferred is not None and structure != "dp":
        raise ValueError(f"transferred roles need structure='dp', got {structure!r}")
    n_units, n_feat = data.n_units, data.n_action_features
    if transferred is not None and transferred.theta.shape[1] != n_feat:
        raise ValueError(
            f"transferred roles have {transferred.theta.shape[1]} action features, "
            f"the data {n_feat}"
        )
    new_roles = {"dp": max_roles, "independent": n_units, "single": 1}[structure]
    n_old = transferred.n_roles if transferred is not None else 0
    coords = {
        "unit": list(unit_names) if unit_names is not None else list(range(n_units)),
        "role": list(range(n_old + new_roles)),
        "action_feature": list(action_feature_names or range(n_feat)),
        "unit_feature": list(unit_feature_names or range(data.unit_features.shape[1])),
    }
    if transferred is not None and transferred.frozen:
        coords["new_role"] = list(range(n_old, n_old + new_roles))
    with pm.Model(coords=coords) as model:
        if transferred is not None and transferred.frozen:
            theta_new = pm.Normal("theta_new", 0.0, sigma, dims=("new_role", "action_feature"))
            theta = pm.Deterministic(
                "theta",
                pt.concatenate([pt.as_tensor_variable(transferred.theta), theta_new], axis=0),
                dims=("role", "action_feature"),
            )
        else:
            mu = np.zeros((n_old + new_roles, n_feat))
            if transferred is not None:
                mu[:n_old] = transferred.theta
            theta = pm.Normal("theta", mu, sigma, dims=("role", "action_feature"))
        if structure == "dp":
            n_slots = n_old + new_roles
            assignment = pm.Categorical(
                "assignment", p=np.full(n_slots, 1.0 / n_slots), dims="unit"
            )
            log_width = pm.Normal("log_kernel_width", 0.0, 1.0, dims="unit_feature")
            pooled = data.unit_features
            if transferred is not None:
                pooled = np.concatenate([data.unit_features, transferred.unit_features])
            scaled = standardise(pooled)
            pm.Potential(
                "role_assignment",
                kernel_crp_log_prob(
                    assignment,
                    scaled[:n_units],
                    log_width,
                    alpha,
                    n_slots,
                    scaled[n_units:] if transferred is not None else None,
                    transferred.assignments if transferred is not None else None,
                ),
            )
            theta_units = theta[assignment]
        else:
            theta_units = theta[fixed_assignments(structure, n_units)]
        log_target = _pt_episode_log_probs(theta_units, data)
        log_u = pm.Deterministic(
            "log_expected_return",
            log_importance_return(
                log_target,
                pytensor.shared(data.log_behaviour),
                pytensor.shared(data.utility),
                estimator,
            ),
        )
        # A Potential renames the variable it wraps; give it its own node so the
        # deterministic keeps its name.
        pm.Potential("expected_return", log_u + 0.0)
    return model
