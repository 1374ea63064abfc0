"""The expert-response model of trajectory preference queries (thesis ch. 6, sec. 6.2.1).

A trajectory preference query (TPQ) is a pair of K-step trajectories (ξ_i, ξ_j) from a common
start state s. The expert prefers ξ_i (y = 1) with probability

    P(y = 1 | ξ_i, ξ_j, θ*) = Φ(f*(ξ_i, ξ_j, θ*) / σ_r),                     (sec. 6.2.1)
    f*(ξ_i, ξ_j, θ) = d(ξ_j, θ) − d(ξ_i, θ),
    d(ξ, θ) = E_{ξ* ~ P(· | θ, s)} f(ξ, ξ*),
    f(ξ, ξ') = Σ_{t=0}^{K} k([s_t, a_t], [s'_t, a'_t]),   k = ‖s − s'‖ + ‖a − a'‖,

with the latent target policy θ* ~ N(μ, σ² I) (thesis: μ = 0, σ² = 2, σ_r² = 1). States and
actions are real vectors: observations, and each discrete action's vector in a domain's
*action table* (e.g. the torque). The state-action kernel ``k`` is any function with the
signature of :func:`state_action_distance`.

This module declares; it does not simulate or sample. The expectation d(ξ, θ) has no closed
form; :func:`preference_model` declares the likelihood on a *trajectory bank*
(:class:`PreferenceBank`): for every query, N trajectories ξ*_n drawn from its start state
by proposal policies, so that

    d̂(ξ, θ) = Σ_n w̃_n(θ) f(ξ, ξ*_n),   w̃(θ) = softmax_n(log P(ξ*_n | θ) − log q(ξ*_n)),

the self-normalised importance-sampling estimate of d. Only the policy terms of log P(ξ | θ)
enter (the start state and the transitions are common to θ and the proposal q, and cancel),
so d̂ is a deterministic, differentiable function of θ and NUTS applies. Building the bank and
refreshing it from the posterior is :mod:`bayesrl.inference.preference`.

What this adds to PyMC: the trajectory-comparison likelihood itself (a probit over an
importance-weighted expectation of trajectory distances) written once against the array
namespace of :mod:`bayesrl.models.policy`, so the PyMC graph, the numpy evaluation of
many θ at once (EBC's prior sample, sec. 6.3.2) and the tests use one expression.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import pymc as pm
from numpy.typing import NDArray
from scipy import special

from bayesrl.models.policy import SoftmaxPolicy, array_namespace, log_softmax
from bayesrl.utils import FloatArray

#: ``k(s, a, s', a') -> ...``: distance of state-action pairs ``... x obs_dim``, ``... x act_dim``.
StateActionKernel = Callable[[Any, Any, Any, Any], Any]

#: Thesis defaults (sec. 6.4.1): prior mean μ, prior standard deviation σ (σ² = 2), σ_r.
PRIOR_MU = 0.0
PRIOR_SIGMA = math.sqrt(2.0)
SIGMA_R = 1.0


def state_action_distance(s: Any, a: Any, s2: Any, a2: Any) -> Any:
    """The thesis's kernel k([s, a], [s', a']) = ‖s − s'‖ + ‖a − a'‖ (sec. 6.2.1).

    Args:
        s, s2: ``... x obs_dim`` states.
        a, a2: ``... x act_dim`` action vectors.

    Returns:
        ``...`` distances.

    >>> float(state_action_distance(np.array([0.0, 0.0]), np.array([1.0]),
    ...                             np.array([3.0, 4.0]), np.array([-1.0])))
    7.0
    """
    return np.linalg.norm(s - s2, axis=-1) + np.linalg.norm(a - a2, axis=-1)


def trajectory_distance(
    obs: FloatArray,
    act: FloatArray,
    obs2: FloatArray,
    act2: FloatArray,
    kernel: StateActionKernel = state_action_distance,
) -> FloatArray:
    """f(ξ, ξ') = Σ_{t=0}^{K} k([s_t, a_t], [s'_t, a'_t]), the trajectory comparison (6.2.1).

    The sum runs over the K + 1 states s_0 … s_K; the final state has no action, so a_K is
    the zero vector in both trajectories (only its state term counts). Steps past an
    episode's end hold the final state and a zero action vector (see :func:`action_vectors`).

    Args:
        obs, obs2: ``... x (K+1) x obs_dim`` states (broadcasting).
        act, act2: ``... x K x act_dim`` action vectors.
        kernel: the state-action kernel.

    Returns:
        ``...`` distances.

    >>> s = np.zeros((3, 1)); a = np.zeros((2, 1))
    >>> float(trajectory_distance(s, a, s + 1.0, a + 2.0))
    7.0
    """
    if obs.shape[-2] != act.shape[-2] + 1 or obs2.shape[-2] != act2.shape[-2] + 1:
        raise ValueError(
            f"trajectories need K+1 states for K actions, got states {obs.shape} with actions "
            f"{act.shape} and states {obs2.shape} with actions {act2.shape}"
        )
    pad = [(0, 0)] * (act.ndim - 2) + [(0, 1), (0, 0)]
    pad2 = [(0, 0)] * (act2.ndim - 2) + [(0, 1), (0, 0)]
    steps = kernel(obs, np.pad(act, pad), obs2, np.pad(act2, pad2))
    return np.asarray(steps).sum(axis=-1)


def action_vectors(table: FloatArray, actions: NDArray[Any], mask: NDArray[np.bool_]) -> FloatArray:
    """Discrete actions ``... x K`` as real vectors ``... x K x act_dim``; zero where masked.

    ``table[a]`` is the real vector of action ``a`` (e.g. mountain car: push −1 or +1).
    """
    vec = np.asarray(table, dtype=np.float64)[np.asarray(actions)]
    return np.where(np.asarray(mask)[..., None], vec, 0.0)


def response_probability(f_star: Any, sigma_r: float = SIGMA_R) -> Any:
    """P(y = 1) = Φ(f* / σ_r), the probit response of sec. 6.2.1 (numpy).

    >>> round(float(response_probability(1.6448536269514722)), 6)
    0.95
    """
    return special.ndtr(np.asarray(f_star) / sigma_r)


def _log_ndtr(x: Any, xp: Any) -> Any:
    """log Φ(x), numerically stable, in numpy or PyTensor."""
    if xp.__name__.startswith("pytensor"):
        from pymc.distributions.dist_math import normal_lcdf

        return normal_lcdf(0.0, 1.0, x)
    return special.log_ndtr(x)


def _pytensor_logsumexp(x: Any) -> Any:
    """logsumexp over the last axis of a PyTensor matrix, stable under graph rewrites.

    ``pt.logsumexp(x, axis=-1).reshape(...)`` is *not* stable in PyTensor 2.x: with the
    reshape after it, the compiled graph becomes ``log(sum(exp(x)))`` without the max shift,
    which overflows for logits beyond exp's range (docs/decisions.md). Writing the shift out
    survives the rewrites; the shift is ``disconnected_grad`` so the gradient is exactly the
    softmax.
    """
    import pytensor.tensor as pt
    from pytensor.gradient import disconnected_grad

    m = disconnected_grad(pt.max(x, axis=-1, keepdims=True))
    return m[..., 0] + pt.log(pt.sum(pt.exp(x - m), axis=-1))


@dataclass(frozen=True)
class TrajectoryPreferenceQuery:
    """A TPQ (ξ_i, ξ_j) from a common start state (sec. 6.1), in the kernel's terms.

    Attributes:
        start: the full simulator state s both trajectories start from (``state_dim``).
        obs_i, obs_j: ``(K+1) x obs_dim`` observed states of ξ_i and ξ_j.
        act_i, act_j: ``K x act_dim`` action vectors (zero past an episode's end).
    """

    start: FloatArray
    obs_i: FloatArray
    act_i: FloatArray
    obs_j: FloatArray
    act_j: FloatArray

    def __post_init__(self) -> None:
        k = self.act_i.shape[0]
        for name, arr, rows in (
            ("obs_i", self.obs_i, k + 1),
            ("obs_j", self.obs_j, k + 1),
            ("act_j", self.act_j, k),
        ):
            if arr.ndim != 2 or arr.shape[0] != rows:
                raise ValueError(f"{name} must have {rows} rows (K = {k}), got shape {arr.shape}")

    @property
    def K(self) -> int:
        """Trajectory length K."""
        return int(self.act_i.shape[0])


@dataclass(frozen=True)
class PreferenceBank:
    """The inputs of the bank likelihood: Q answered queries, N bank trajectories each.

    Attributes:
        phi: ``Q x N x K x n_features`` policy features φ(s_t) along the bank trajectories.
        actions: ``Q x N x K`` the bank's discrete actions.
        mask: ``Q x N x K`` true on real steps (an episode can end before K).
        log_proposal: ``Q x N`` log q(ξ*_n), the proposal's policy log-density of each
            bank trajectory (a mixture over the proposal policies).
        dist_i, dist_j: ``Q x N`` f(ξ_i, ξ*_n) and f(ξ_j, ξ*_n).
        y: ``Q`` responses, 1 where ξ_i was preferred.
        action_stats: ``Q x N x d`` :func:`bank_action_statistics` of the trajectories.
    """

    phi: FloatArray
    actions: NDArray[np.int64]
    mask: NDArray[np.bool_]
    log_proposal: FloatArray
    dist_i: FloatArray
    dist_j: FloatArray
    y: NDArray[np.int64]
    action_stats: FloatArray

    def __post_init__(self) -> None:
        q, n = self.log_proposal.shape
        for name in ("dist_i", "dist_j"):
            if getattr(self, name).shape != (q, n):
                raise ValueError(
                    f"{name} must have shape {(q, n)}, got {getattr(self, name).shape}"
                )
        if self.phi.shape[:2] != (q, n) or self.mask.shape != self.phi.shape[:3]:
            raise ValueError(
                f"phi {self.phi.shape} and mask {self.mask.shape} must lead with {(q, n)}, K"
            )
        if self.y.shape != (q,) or not np.all((self.y == 0) | (self.y == 1)):
            raise ValueError(f"y must be {q} responses in {{0, 1}}, got {self.y!r}")

    @property
    def n_queries(self) -> int:
        return int(self.y.shape[0])


def bank_action_statistics(
    policy: SoftmaxPolicy, phi: FloatArray, actions: NDArray[Any], mask: NDArray[np.bool_]
) -> FloatArray:
    """G = Σ_t mask_t · onehot(a_t) ⊗ φ(s_t), ``... x d``: the linear part of log P(ξ | θ).

    For the log-linear policy Σ_t log π(a_t | s_t, θ) = θ · G − Σ_t mask_t logsumexp_b θ_b·φ(s_t),
    so the bank's log-densities need only G and one ``(steps x F) @ (F x A)`` product.
    """
    onehot = np.asarray(actions)[..., None] == np.arange(policy.n_actions)
    weighted = (onehot & np.asarray(mask)[..., None])[..., None] * np.asarray(phi)[..., None, :]
    return weighted.sum(axis=-3).reshape((*np.shape(actions)[:-1], policy.dim))


def bank_log_density(
    theta: Any, bank: PreferenceBank | dict[str, Any], policy: SoftmaxPolicy
) -> Any:
    """Σ_t log π(a_t | s_t, θ) of every bank trajectory: ``... x Q x N`` (sec. 6.2.2).

    Exactly ``policy.log_prob`` summed over the real steps (tested), written as
    θ · G − Σ_t logsumexp_b θ_b·φ(s_t) so that PyTensor's graph is two matrix products:
    the gradient NUTS needs costs O(Q·N·K·F·A) with no K-fold broadcast intermediates.
    ``theta`` is ``d`` (numpy, torch, PyTensor) or ``P x d`` (numpy).

    Logits beyond exp's range (≈ 709) are ordinary on the bicycle, whose quadratic features
    of a fallen bike's spinning handlebar are large (docs/decisions.md). The PyTensor branch
    therefore max-shifts the normaliser itself (see :func:`_pytensor_logsumexp`) and drops
    masked steps with a ``switch`` rather than a product, so a step past an episode's end can
    never contribute ``inf · 0 = NaN``.
    """
    b = bank if isinstance(bank, dict) else bank.__dict__
    phi, mask, stats = b["phi"], b["mask"], b["action_stats"]
    xp = array_namespace(theta, phi)
    a, f = policy.n_actions, policy.n_features
    if xp.__name__.startswith("pytensor"):
        q, n, k = phi.shape[0], phi.shape[1], phi.shape[2]
        logits = xp.dot(phi.reshape((q * n * k, f)), theta.reshape((a, f)).T)
        norm = _pytensor_logsumexp(logits).reshape((q, n, k))
        steps = xp.switch(xp.neq(mask, 0), norm, 0.0)
        return xp.dot(stats, theta) - xp.sum(steps, axis=-1)
    if not xp.__name__.endswith("numpy"):
        lead = tuple(theta.shape[:-1])
        w = theta.reshape((*lead, a, f))
        logits = xp.matmul(phi.reshape((*((1,) * len(lead)), -1, f)), xp.swapaxes(w, -1, -2))
        norm = special.logsumexp(np.asarray(logits), axis=-1).reshape((*lead, *mask.shape))
        linear = xp.sum(stats * theta.reshape((*lead, 1, 1, theta.shape[-1])), axis=-1)
        return linear - xp.sum(norm * mask, axis=-1)
    return _numpy_bank_log_density(np.asarray(theta, dtype=np.float64), phi, mask, stats, a)


def _numpy_bank_log_density(
    theta: FloatArray, phi: FloatArray, mask: Any, stats: FloatArray, n_actions: int
) -> FloatArray:
    """The numpy branch of :func:`bank_log_density` for ``theta`` ``... x d``.

    One GEMM gives the logits of all P policies at every bank step (steps x P·A), the
    normaliser is a max-shifted logsumexp over the A actions (log1p form for two actions),
    and the masked sum over steps and the linear term θ · G are two more matrix products:
    what makes batched evaluation of many policies (the samplers' proposals) cheap.
    """
    lead = theta.shape[:-1]
    thetas = theta.reshape(-1, theta.shape[-1])
    p, d = thetas.shape
    q, n, k, f = phi.shape
    logits = (phi.reshape(q * n * k, f) @ thetas.reshape(p * n_actions, f).T).reshape(
        q * n * k, p, n_actions
    )
    if n_actions == 2:
        gap = logits[..., 1] - logits[..., 0]
        norm = np.maximum(logits[..., 0], logits[..., 1]) + np.log1p(np.exp(-np.abs(gap)))
    else:
        top = logits.max(axis=-1)
        norm = top + np.log(np.exp(logits - top[..., None]).sum(axis=-1))
    # Σ_t mask_t · norm_t per trajectory: (Q·N) x K x P against the mask, as a batched product.
    steps = np.einsum(
        "rkp,rk->rp", norm.reshape(q * n, k, p), np.asarray(mask, np.float64).reshape(q * n, k)
    )
    out = (stats.reshape(q * n, d) @ thetas.T - steps).T.reshape(p, q, n)
    return out.reshape((*lead, q, n))


def expected_dissimilarity(
    theta: Any, bank: PreferenceBank | dict[str, Any], policy: SoftmaxPolicy
) -> Any:
    """The bank estimates (d̂(ξ_i, θ), d̂(ξ_j, θ)), each ``... x Q`` (sec. 6.2.1, 6.2.2).

    ``theta`` is ``d`` (numpy or PyTensor) or ``P x d`` (numpy: P policies at once);
    ``bank`` is a :class:`PreferenceBank` or a dict of its arrays (e.g. PyMC data).
    """
    b = bank if isinstance(bank, dict) else bank.__dict__
    log_p = bank_log_density(theta, bank, policy)
    xp = array_namespace(log_p)
    w = xp.exp(log_softmax(log_p - b["log_proposal"], xp))
    return xp.sum(w * b["dist_i"], axis=-1), xp.sum(w * b["dist_j"], axis=-1)


def log_likelihood(
    theta: Any,
    bank: PreferenceBank | dict[str, Any],
    policy: SoftmaxPolicy,
    sigma_r: float = SIGMA_R,
) -> Any:
    """Per-query log P(y_q | ξ_i, ξ_j, θ) = log Φ((2y − 1) f̂* / σ_r), ``... x Q`` (sec. 6.2.2).

    Scale (our choice where the thesis is silent): the thesis's kernel and σ_r = 1 on every
    domain, without per-dimension state scales (a scaled kernel can be passed as ``kernel``).
    f sums K + 1 steps, so on long queries (the bicycle, K = 300) it is large and the expert
    is in effect deterministic (docs/decisions.md). log Φ is evaluated stably in the tail
    (scipy's ``log_ndtr``, PyMC's ``normal_lcdf``), and the bank log-density stays finite for
    large logits (:func:`bank_log_density`), which is what SMC's tempering needs.

    >>> from bayesrl.models.policy import SoftmaxPolicy
    >>> policy = SoftmaxPolicy(n_features=1, n_actions=2)
    >>> phi, actions, mask = np.ones((1, 2, 1, 1)), np.array([[[0], [1]]]), np.ones((1, 2, 1), bool)
    >>> bank = PreferenceBank(phi=phi, actions=actions, mask=mask,
    ...     log_proposal=np.log(np.full((1, 2), 0.5)), dist_i=np.array([[0.0, 2.0]]),
    ...     dist_j=np.array([[2.0, 0.0]]), y=np.array([1]),
    ...     action_stats=bank_action_statistics(policy, phi, actions, mask))
    >>> # θ = 0 picks both actions with probability 1/2: d_i = d_j = 1, so P(y = 1) = Φ(0).
    >>> float(np.exp(log_likelihood(np.zeros(2), bank, policy))[0])
    0.5
    """
    b = bank if isinstance(bank, dict) else bank.__dict__
    d_i, d_j = expected_dissimilarity(theta, bank, policy)
    xp = array_namespace(d_i)
    sign = 2.0 * b["y"] - 1.0
    return _log_ndtr(sign * (d_j - d_i) / sigma_r, xp)


def preference_model(
    bank: PreferenceBank,
    policy: SoftmaxPolicy,
    prior_mu: float = PRIOR_MU,
    prior_sigma: float = PRIOR_SIGMA,
    sigma_r: float = SIGMA_R,
) -> pm.Model:
    """The PyMC model P(θ*) Π_q P(y_q | ξ_i, ξ_j, θ*) of sec. 6.2 on a trajectory bank.

    θ* ~ N(μ, σ² I) over the policy parameters (dims ``param``); the responses
    y ~ Bernoulli(Φ(f̂*/σ_r)) are a ``pm.CustomDist`` (dims ``query``) whose log-probability
    is the stable log Φ((2y − 1) f̂*/σ_r), and whose random draws are the model's own responses
    (so prior/posterior predictive checks work). The bank arrays are ``pm.Data``: a new bank
    of any size is set with ``pm.set_data`` without rebuilding or recompiling the model.
    f̂* is not stored as a deterministic (its point function would be recompiled by every
    ``pm.sample``); :func:`expected_dissimilarity` evaluates it on draws.

    Args:
        bank: the answered queries and their trajectory bank.
        policy: the learner's policy class (softmax, sec. 6.4.1).
        prior_mu, prior_sigma: the prior N(μ, σ² I) (thesis: 0 and √2).
        sigma_r: the response noise σ_r (thesis: 1).
    """
    if not isinstance(policy, SoftmaxPolicy) or policy.n_factors != 1:
        raise ValueError(
            f"the preference model needs a one-controller SoftmaxPolicy, got {policy!r}"
        )
    for name, value in (("prior_sigma", prior_sigma), ("sigma_r", sigma_r)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    coords = {
        "param": np.arange(policy.dim),
        "query": np.arange(bank.n_queries),
        "bank": np.arange(bank.log_proposal.shape[1]),
        "step": np.arange(bank.phi.shape[2]),
        "feature": np.arange(policy.n_features),
    }
    with pm.Model(coords=coords) as model:
        data = {
            "phi": pm.Data("phi", bank.phi, dims=("query", "bank", "step", "feature")),
            "action_stats": pm.Data(
                "action_stats", bank.action_stats, dims=("query", "bank", "param")
            ),
            "mask": pm.Data("mask", bank.mask.astype(np.int8), dims=("query", "bank", "step")),
            "log_proposal": pm.Data("log_proposal", bank.log_proposal, dims=("query", "bank")),
            "dist_i": pm.Data("dist_i", bank.dist_i, dims=("query", "bank")),
            "dist_j": pm.Data("dist_j", bank.dist_j, dims=("query", "bank")),
        }
        y = pm.Data("y", bank.y, dims="query")
        theta = pm.Normal("theta", mu=prior_mu, sigma=prior_sigma, dims="param")
        d_i, d_j = expected_dissimilarity(theta, data, policy)
        f_star = d_j - d_i

        def logp(value: Any, f: Any) -> Any:
            import pytensor.tensor as pt

            return _log_ndtr((2.0 * value - 1.0) * f / sigma_r, pt)

        def random(f: Any, rng: np.random.Generator | None = None, size: Any = None) -> Any:
            rng = np.random.default_rng() if rng is None else rng
            return (rng.random(size) < special.ndtr(f / sigma_r)).astype(np.int64)

        pm.CustomDist("y_obs", f_star, logp=logp, random=random, observed=y, dims="query")
    return model


# --- The bank log-likelihood and its gradient as compiled loops (for the NUTS of nutpie) ---

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class PackedBank:
    """A :class:`PreferenceBank` laid out for :func:`bank_log_likelihood_and_gradient`.

    The policy terms are written relative to action 0: with v_b = θ_b − θ_0,
    log P(ξ | θ) = G′ · θ − Σ_t mask_t · log(1 + Σ_{b≥1} exp(v_b · φ(s_t))), where G′ is
    G (:func:`bank_action_statistics`) with Σ_t mask_t φ(s_t) subtracted from action 0's
    block. Each step then needs A − 1 dot products instead of A (one for two actions).

    Only the real steps are kept, trajectory after trajectory: a fallen bicycle's huge
    features past an episode's end are never read, so they cannot produce inf or NaN.

    Attributes:
        phi: ``M x F`` features of the M real bank steps (C order, trajectory r's steps
            at rows ``offsets[r]:offsets[r + 1]``).
        offsets: ``Q·N + 1`` where each trajectory's steps start.
        stats: ``(Q·N) x d`` G′.
        log_proposal, gap: ``Q x N`` log q(ξ*_n) and f(ξ_j, ξ*_n) − f(ξ_i, ξ*_n).
        sign: ``Q`` (2y − 1)/σ_r.
        n_actions: actions.
    """

    phi: FloatArray
    offsets: NDArray[np.int64]
    stats: FloatArray
    log_proposal: FloatArray
    gap: FloatArray
    sign: FloatArray
    n_actions: int


def pack_bank(bank: PreferenceBank, policy: SoftmaxPolicy, sigma_r: float = SIGMA_R) -> PackedBank:
    """Lay ``bank`` out for :func:`bank_log_likelihood_and_gradient` (once per update)."""
    q, n, k, f = bank.phi.shape
    mask = np.asarray(bank.mask, dtype=bool).reshape(q * n, k)
    phi = np.asarray(bank.phi, dtype=np.float64).reshape(q * n, k, f)
    stats = np.array(bank.action_stats.reshape(q * n, policy.dim), dtype=np.float64)
    stats[:, :f] -= np.where(mask[..., None], phi, 0.0).sum(axis=1)
    lengths = mask.sum(axis=1)
    return PackedBank(
        phi=np.ascontiguousarray(phi[mask]),
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        stats=np.ascontiguousarray(stats),
        log_proposal=np.ascontiguousarray(bank.log_proposal, dtype=np.float64),
        gap=np.ascontiguousarray(bank.dist_j - bank.dist_i, dtype=np.float64),
        sign=(2.0 * np.asarray(bank.y, dtype=np.float64) - 1.0) / sigma_r,
        n_actions=policy.n_actions,
    )


@numba.njit(cache=True, nogil=True)
def _bank_weights(
    logits: Any, offsets: Any, linear: Any, log_proposal: Any, gap: Any, probs: Any
) -> tuple[Any, Any]:
    """(D_j − D_i per query, the weights w̃ ``Q x N``) from the steps' contrast logits.

    ``logits`` ``M x (A−1)`` are v_b · φ(s_t); ``linear`` ``Q·N`` is G′ · θ. Fills ``probs``
    with π_b(s_t), b ≥ 1, which the gradient needs. One pass over the steps, per step one
    exponential per contrast and one reciprocal. The log-partition log(1 + Σ_b e^{s_b}) is
    max-shifted, top + log(e^{−top} + Σ_b e^{s_b − top}), whose largest term is 1 and needs
    no exponential; the logarithms of a trajectory's partitions are taken once, of their
    product (each factor lies in [1, A], and the product is folded into the sum before it
    passes 1e200, so it never overflows). The two-action case has no data-dependent branch
    (selects, not jumps): the logits' signs are what a branch predictor cannot learn.
    """
    q, n = log_proposal.shape
    c = logits.shape[1]
    w = np.empty((q, n))
    dd = np.empty(q)
    for qq in range(q):
        top_w = -np.inf
        for nn in range(n):
            r = qq * n + nn
            acc = linear[r]
            prod = 1.0
            if c == 1:
                for m in range(offsets[r], offsets[r + 1]):
                    s = logits[m, 0]
                    a = abs(s)
                    e = math.exp(-a)
                    t = 1.0 + e
                    acc -= max(s, 0.0)
                    probs[m, 0] = (e if s <= 0.0 else 1.0) / t
                    prod *= t
                    if prod > 1e200:
                        acc -= math.log(prod)
                        prod = 1.0
            else:
                for m in range(offsets[r], offsets[r + 1]):
                    top, arg = 0.0, -1  # the largest of action 0's 0 and the contrasts
                    for b in range(c):
                        if logits[m, b] > top:
                            top, arg = logits[m, b], b
                    tot = 1.0 if arg < 0 else math.exp(-top)
                    for b in range(c):
                        e = 1.0 if b == arg else math.exp(logits[m, b] - top)
                        probs[m, b] = e
                        tot += e
                    inv = 1.0 / tot
                    for b in range(c):
                        probs[m, b] *= inv
                    acc -= top
                    prod *= tot
                    if prod > 1e200:
                        acc -= math.log(prod)
                        prod = 1.0
            acc -= math.log(prod)
            lw = acc - log_proposal[qq, nn]
            w[qq, nn] = lw
            top_w = max(top_w, lw)
        tot_w = 0.0
        for nn in range(n):
            e = math.exp(w[qq, nn] - top_w)
            w[qq, nn] = e
            tot_w += e
        inv = 1.0 / tot_w
        s = 0.0
        for nn in range(n):
            w[qq, nn] *= inv
            s += w[qq, nn] * gap[qq, nn]
        dd[qq] = s
    return dd, w


@numba.njit(cache=True, nogil=True)
def _scale_steps(probs: Any, offsets: Any, per_trajectory: Any) -> None:
    """``probs[m] *= per_trajectory[r]`` for every step m of trajectory r, in place."""
    c = probs.shape[1]
    for r in range(len(offsets) - 1):
        coef = per_trajectory[r]
        for m in range(offsets[r], offsets[r + 1]):
            for b in range(c):
                probs[m, b] *= coef


def bank_log_likelihood_and_gradient(
    theta: FloatArray, packed: PackedBank
) -> tuple[float, FloatArray]:
    """Σ_q log P(y_q | ξ_i, ξ_j, θ) of :func:`log_likelihood` and its gradient in θ (sec. 6.2.2).

    The same function as the PyMC graph of :func:`preference_model` (tested against its
    compiled log-density and gradient), written as two compiled loops over the bank steps
    (the log-partitions and the weights; the action probabilities scaled per trajectory)
    between matrix products (the contrast logits in, the expected features out): at 50
    queries of mountain car (8,000 bank steps) it is several times cheaper than PyTensor's
    graph (``benchmarks/bench_bank_gradient.py``), and NUTS spends all its time here. The
    chain rule: with z_q = (2y − 1)(D_j − D_i)/σ_r, D = Σ_n w̃_n f_n and w̃ = softmax(log P −
    log q), ∂ log Φ(z_q)/∂ log P(ξ*_n | θ) = g_q w̃_n (Δf_n − ΔD_q) with g_q the inverse Mills
    ratio times (2y − 1)/σ_r; ∂ log P/∂θ is G′ minus the policy's expected features.
    log Φ is scipy's ``log_ndtr`` (stable far into the tail, as the bicycle needs).
    """
    theta = np.ascontiguousarray(theta, dtype=np.float64)
    f = packed.phi.shape[1]
    contrasts = theta.reshape(packed.n_actions, f)
    contrasts = contrasts[1:] - contrasts[0]
    logits = packed.phi @ contrasts.T
    probs = np.empty_like(logits)
    dd, w = _bank_weights(
        logits, packed.offsets, packed.stats @ theta, packed.log_proposal, packed.gap, probs
    )
    z = packed.sign * dd
    log_cdf = special.log_ndtr(z)
    g = packed.sign * np.exp(-0.5 * z * z - _LOG_SQRT_2PI - log_cdf)
    # ∂ Σ_q log Φ(z_q) / ∂ log P(ξ_r | θ), and through ∂ log P(ξ_r | θ)/∂θ (G′_r plus, per
    # contrast b, the expected features Σ_t π_b(s_t) φ(s_t) added to action 0's block and
    # taken from action b's) to θ: two matrix products over the steps.
    per_trajectory = (g[:, None] * w * (packed.gap - dd[:, None])).reshape(-1)
    grad = per_trajectory @ packed.stats
    _scale_steps(probs, packed.offsets, per_trajectory)
    expected = probs.T @ packed.phi  # (A − 1) x F
    grad[f:] -= expected.reshape(-1)
    grad[:f] += expected.sum(axis=0)
    return float(log_cdf.sum()), grad
