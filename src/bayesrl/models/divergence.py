"""Trajectory-density divergences behind the behaviour-based kernel (thesis sec. 5.2.1–5.2.2).

The behaviour-based kernel (BBK) compares policies by their trajectory densities P(ξ | θ):

    D(θ_i, θ_j) = √KL(P(ξ|θ_i) ‖ P(ξ|θ_j)) + √KL(P(ξ|θ_j) ‖ P(ξ|θ_i)),
    K(θ_i, θ_j) = exp(−α · D(θ_i, θ_j))                                   (sec. 5.2.1).

This module only *estimates* D from trajectory data; no model of the dynamics is needed,
because in log P(ξ|θ_i) − log P(ξ|θ_j) the start-state and transition terms cancel and what
remains is Σ_t log π(a_t | s_t, θ_i) − log π(a_t | s_t, θ_j) (sec. 5.2.2). The estimators:

- :func:`trajectory_log_likelihood`: the policy part of log P(ξ | θ) for every trajectory of
  a :class:`TrajectoryBank`, for a batch of θ (``... x d`` → ``... x N``), through the same
  ``policy.log_prob`` that roll-outs, BoTorch and PyMC use, differentiable in θ.
- :func:`observed_kl` / :func:`observed_divergence`: between two *observed* policies, the
  Monte-Carlo estimate from each policy's own trajectories ξ_i,

      KL̂(i ‖ j) = (1/|ξ_i|) Σ_{ξ∈ξ_i} [log P(ξ|θ_i) − log P(ξ|θ_j)],
      D̂(θ_i, θ_j) = √max(KL̂(i‖j), 0) + √max(KL̂(j‖i), 0)             (``n x n``).

  The thesis writes the two terms as plain sums and without the roots; we average (the
  estimate of the expectation, so D̂ does not grow with the number of episodes E) and keep
  the roots of the definition of D. A finite sample can give KL̂ < 0, hence the max.
- :func:`new_policy_kl` / :func:`new_policy_divergence`: between a *new* θ with no
  trajectories (a candidate of the expected-improvement search) and each observed θ_j,
  importance sampling with ξ_j only. With w(ξ) = P(ξ|θ)/P(ξ|θ_j) (again only the policy
  terms) and w̃ the weights normalised within ξ_j,

      KL̂(θ ‖ θ_j) = Σ_{ξ∈ξ_j} w̃(ξ) log w(ξ),     KL̂(θ_j ‖ θ) = (1/|ξ_j|) Σ_{ξ∈ξ_j} −log w(ξ),

  and D̂(θ, θ_j) from both through the smoothed root below (``batch x n``). The thesis uses
  the plain ratio, Σ w log w. We self-normalise because w is a product of T per-step
  ratios: its spread grows exponentially with the horizon, so the plain average is dominated
  by one trajectory and overflows for long episodes, while the self-normalised (ratio)
  estimator is consistent, bounded by max |log w| and computed stably with log-sum-exp. The
  price is an O(1/|ξ_j|) bias. The reverse direction needs no weights: ξ_j are samples of
  P(ξ|θ_j) already.

Square roots: √x has an infinite derivative at 0, and gradients of the acquisition function
w.r.t. θ pass through D̂, so both directions use r_ε(x) = √(max(x, 0) + ε) − √ε: r_ε(0) = 0,
the derivative is at most 1/(2√ε), and |r_ε(x) − √x| ≤ √ε. ``eps = 0`` gives the exact root.
Both D̂ functions share the default ε, so K(X, X) and K(x, X) apply the same map from KL̂
to D̂.

Not a kernel: the estimated matrix exp(−α D̂) need not be positive semi-definite (D is not
a Hilbertian metric and D̂ is noisy; sec. 5.2.1 notes the divergence itself is not PSD). The
kernel class that consumes these estimates is responsible for that; this module estimates D.

Shapes: N trajectories in the bank, of at most T steps, owned by n observed policies; θ is
``... x d`` (any batch shape, usually ``batch x d``), log-likelihoods ``... x N``,
divergences ``... x n``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import Any, cast

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch.utils.checkpoint import checkpoint

from bayesrl.models.policy import LinearGaussianPolicy, Policy, SoftmaxPolicy
from bayesrl.models.trajectory_bank import TrajectoryBank
from bayesrl.utils import check_positive_int

#: Default ε of the smoothed square root r_ε(x) = √(max(x, 0) + ε) − √ε (bias ≤ 1e-4).
DEFAULT_EPS = 1e-8

#: Default cap on the elements of the largest intermediate of one log-likelihood chunk
#: (2**24 float64 ≈ 134 MB); see :func:`trajectory_log_likelihood`.
DEFAULT_MAX_ELEMENTS = 2**24


def _check_bank(policy: Policy, bank: TrajectoryBank) -> None:
    if bank.n_policies == 0:
        raise ValueError("bank holds no observed policies; append trajectories first")
    if policy.n_features != bank.features.shape[-1]:
        raise ValueError(
            f"policy has {policy.n_features} features but the bank's features have "
            f"{bank.features.shape[-1]}"
        )
    if policy.dim != bank.theta.shape[-1]:
        raise ValueError(
            f"policy has {policy.dim} parameters but the bank's theta has {bank.theta.shape[-1]}"
        )
    if isinstance(policy, SoftmaxPolicy):
        expected = () if policy.n_factors == 1 else (policy.n_factors,)
        discrete = True
    else:
        assert isinstance(policy, LinearGaussianPolicy)
        expected, discrete = (policy.action_dim,), False
    got = tuple(bank.actions.shape[2:])
    if got != expected or bank.actions.is_floating_point() == discrete:
        kind = "integer" if discrete else "float"
        raise ValueError(
            f"policy expects {kind} actions of per-step shape {expected}, the bank holds "
            f"{bank.actions.dtype} actions of per-step shape {got}"
        )


def _as_theta(policy: Policy, theta: torch.Tensor | ArrayLike) -> torch.Tensor:
    tensor = theta if isinstance(theta, torch.Tensor) else torch.as_tensor(np.asarray(theta))
    tensor = tensor.to(torch.float64)
    if tensor.ndim == 0 or tensor.shape[-1] != policy.dim:
        raise ValueError(
            f"theta must have shape ... x {policy.dim} (policy parameters), "
            f"got {tuple(tensor.shape)}"
        )
    if not bool(torch.isfinite(tensor).all()):
        raise ValueError("theta must be finite")
    return tensor


def _check_eps(eps: float) -> float:
    if not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be a non-negative finite number, got {eps!r}")
    return float(eps)


def _smooth_root(x: torch.Tensor, eps: float) -> torch.Tensor:
    """r_ε(x) = √(max(x, 0) + ε) − √ε: 0 at x ≤ 0, derivative ≤ 1/(2√ε)."""
    return torch.sqrt(torch.clamp(x, min=0.0) + eps) - math.sqrt(eps)


def _log_likelihood_chunk(
    policy: Policy, bank: TrajectoryBank, theta: torch.Tensor
) -> torch.Tensor:
    # b x 1 x 1 x d against 1 x N x T x F: log-probs b x N x T. ``where`` rather than a product
    # so that a non-finite value at a padded step could not leak into the gradient.
    log_prob = policy.log_prob(theta[:, None, None, :], bank.features[None], bank.actions[None])
    return torch.where(bank.mask, log_prob, 0.0).sum(dim=-1)


def _gaussian_statistics(
    policy: LinearGaussianPolicy, bank: TrajectoryBank
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-trajectory sufficient statistics of a linear-Gaussian policy's log-likelihood.

    Σ_t ‖a_t − Wφ_t‖² = Σ_t ‖a_t‖² − 2⟨W, Σ_t a_t φ_tᵀ⟩ + ⟨W Σ_t φ_t φ_tᵀ, W⟩, so the
    log-likelihood of any W needs only (Σ‖a‖², Σ aφᵀ, Σ φφᵀ, T) per trajectory: O(D·F²)
    per candidate instead of O(T·D·F). Cached on the bank until it grows.
    """
    cached = getattr(bank, "_gaussian_cache", None)
    if cached is not None and cached[0] == bank.n_trajectories:
        return cached[1]
    mask = bank.mask.to(torch.float64)
    actions = bank.actions.reshape(*bank.mask.shape, policy.action_dim) * mask[..., None]
    phi = bank.features * mask[..., None]
    stats = (
        (actions**2).sum(dim=(-1, -2)),
        torch.einsum("ntd,ntf->ndf", actions, phi),
        torch.einsum("ntf,ntg->nfg", phi, phi),
        mask.sum(dim=-1),
    )
    bank._gaussian_cache = (bank.n_trajectories, stats)  # type: ignore[attr-defined]
    return stats


def _gaussian_log_likelihood(
    policy: LinearGaussianPolicy, bank: TrajectoryBank, theta: torch.Tensor
) -> torch.Tensor:
    """``b x d`` → ``b x N``: the exact log-likelihood from :func:`_gaussian_statistics`."""
    s_aa, s_aphi, s_phiphi, count = _gaussian_statistics(policy, bank)
    w = theta.reshape(-1, policy.action_dim, policy.n_features)
    quadratic = (
        s_aa[None]
        - 2.0 * torch.einsum("bdf,ndf->bn", w, s_aphi)
        + torch.einsum("bdf,nfg,bdg->bn", w, s_phiphi, w)
    )
    const = policy.action_dim * (math.log(policy.noise_std) + 0.5 * math.log(2.0 * math.pi))
    return -0.5 * quadratic / policy.noise_std**2 - const * count[None]


def _softmax_statistics(
    policy: SoftmaxPolicy, bank: TrajectoryBank
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The parts of a softmax policy's log-likelihood that do not depend on θ.

    Σ_t log π(a_t | s_t, θ) = ⟨θ, Σ_t e(a_t) ⊗ φ_t⟩ − Σ_t Σ_k logsumexp_b θ_{k,b} · φ_t: the
    first term is linear in θ through one ``d``-vector per trajectory; the second needs the
    real steps only. Returns (``N x d`` linear statistics, ``M x F`` features of the M real
    steps, stacked without padding, ``M`` trajectory of each step). Cached until the bank
    grows.
    """
    cached = getattr(bank, "_softmax_cache", None)
    if cached is not None and cached[0] == bank.n_trajectories:
        return cached[1]
    actions = policy._factored(bank.actions)  # N x T x K
    onehot = torch.nn.functional.one_hot(actions, policy.n_actions).to(torch.float64)
    onehot = onehot * bank.mask[..., None, None]
    linear = torch.einsum("ntka,ntf->nkaf", onehot, bank.features).reshape(-1, policy.dim)
    step_owner = torch.arange(bank.n_trajectories)[:, None].expand_as(bank.mask)[bank.mask]
    stats = (linear, bank.features[bank.mask], step_owner)
    bank._softmax_cache = (bank.n_trajectories, stats)  # type: ignore[attr-defined]
    return stats


def _log_sum_exp_last(x: torch.Tensor) -> torch.Tensor:
    """log Σ exp over a short last axis; several times faster than ``torch.logsumexp`` there.

    Two actions: x₀ + softplus(x₁ − x₀). More: shift by the (detached) maximum — the
    result does not depend on the shift, so its gradient is exact without the max's.
    """
    if x.shape[-1] == 2:
        return x[..., 0] + torch.nn.functional.softplus(x[..., 1] - x[..., 0])
    shift = x.detach().amax(dim=-1, keepdim=True)
    return (x - shift).exp().sum(dim=-1).log() + shift.squeeze(-1)


def _softmax_log_likelihood(
    policy: SoftmaxPolicy, bank: TrajectoryBank, theta: torch.Tensor
) -> torch.Tensor:
    """``b x d`` → ``b x N`` from :func:`_softmax_statistics`.

    The generic path evaluates ``policy.log_prob`` on the padded ``b x N x T x K x A x F``
    broadcast; this one multiplies the ``M x F`` real-step features by the ``F x K·A``
    weights (BLAS), so it skips padded steps and never materialises the feature axis.
    """
    linear, steps, step_owner = _softmax_statistics(policy, bank)
    k, a, f = policy.n_factors, policy.n_actions, policy.n_features
    weights = theta.reshape(-1, k * a, f).transpose(-1, -2)  # b x F x K·A
    logits = (steps @ weights).reshape(theta.shape[0], -1, k, a)  # b x M x K x A
    normaliser = _log_sum_exp_last(logits).sum(dim=-1)  # b x M
    per_trajectory = torch.zeros(
        (theta.shape[0], bank.n_trajectories), dtype=torch.float64
    ).index_add(1, step_owner, normaliser)
    return theta @ linear.T - per_trajectory


def trajectory_log_likelihood(
    policy: Policy,
    theta: torch.Tensor | ArrayLike,
    bank: TrajectoryBank,
    *,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> torch.Tensor:
    """The policy part of log P(ξ | θ), Σ_t mask · log π(a_t | s_t, θ), for every ξ in the bank.

    Thesis sec. 5.2.2: the start-state and transition terms of log P(ξ | θ) do not depend on
    θ and cancel in every ratio the estimators use, so they are left out.

    For a :class:`~bayesrl.models.policy.LinearGaussianPolicy` the sum is computed
    exactly from per-trajectory sufficient statistics (a quadratic form in θ), without
    touching the T steps again. For a :class:`~bayesrl.models.policy.SoftmaxPolicy`
    the linear part is a per-trajectory statistic and the normaliser is one matrix product
    over the M real (unpadded) steps. Any other policy class goes through
    ``policy.log_prob`` on the padded steps.

    Memory: the largest intermediate has about b · M · K · A elements for b parameter vectors
    of a softmax policy (the logits of the M real steps), b · N · T · d for the generic path
    (logits before the reduction over features). The batch is split into
    chunks of at most ``max_elements`` such elements. Without gradients this bounds the peak
    memory to a few times ``max_elements`` float64 values. With gradients each chunk is
    checkpointed (its intermediates are recomputed in the backward pass), so the bound still
    holds at the cost of a second forward pass; a single chunk is never checkpointed.

    Args:
        policy: the policy class of the bank's trajectories.
        theta: ``... x d`` parameters (torch tensors keep their autograd graph).
        bank: the trajectories.
        max_elements: budget per chunk, see above; one θ is always evaluated whole.

    Returns:
        ``... x N`` float64 log-likelihoods, differentiable in ``theta``.

    Raises:
        ValueError: if ``theta``'s last dimension is not ``policy.dim``, ``bank`` is empty or
            ``policy`` does not match the bank's features, parameters or actions.
    """
    theta = _as_theta(policy, theta)
    _check_bank(policy, bank)
    check_positive_int("max_elements", max_elements)
    flat = theta.reshape(-1, policy.dim)
    if isinstance(policy, LinearGaussianPolicy):
        return _gaussian_log_likelihood(policy, bank, flat).reshape(
            *theta.shape[:-1], bank.n_trajectories
        )
    chunk_fn: Callable[[torch.Tensor], torch.Tensor]
    if isinstance(policy, SoftmaxPolicy):
        per_theta = (
            _softmax_statistics(policy, bank)[1].shape[0] * policy.n_factors * policy.n_actions
        )
        chunk_fn = partial(_softmax_log_likelihood, policy, bank)
    else:
        per_theta = bank.n_trajectories * bank.horizon * policy.dim
        chunk_fn = partial(_log_likelihood_chunk, policy, bank)
    out = _chunked(chunk_fn, flat, per_theta, max_elements)
    return out.reshape(*theta.shape[:-1], bank.n_trajectories)


def _chunked(
    chunk_fn: Callable[[torch.Tensor], torch.Tensor],
    flat: torch.Tensor,
    per_theta: int,
    max_elements: int,
) -> torch.Tensor:
    """``chunk_fn`` over ``flat`` (``b x d``) in chunks of at most ``max_elements`` elements
    (``per_theta`` per row), concatenated; chunks are checkpointed under autograd."""
    size = max(1, max_elements // max(per_theta, 1))
    if size >= flat.shape[0]:
        return chunk_fn(flat)
    recompute = torch.is_grad_enabled() and flat.requires_grad
    parts = [
        checkpoint(chunk_fn, part, use_reentrant=False) if recompute else chunk_fn(part)
        for part in torch.split(flat, size)
    ]
    return torch.cat(parts)


#: Estimators of the KLs between a new θ and an observed θ_j, see :func:`new_policy_kl`.
KL_ESTIMATORS = ("log-ratio", "rao-blackwell")


def _check_estimator(estimator: str) -> str:
    if estimator not in KL_ESTIMATORS:
        raise ValueError(f"estimator must be one of {', '.join(KL_ESTIMATORS)}, got {estimator!r}")
    return estimator


def _softmax_owner_statistics(
    policy: SoftmaxPolicy, bank: TrajectoryBank
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What the per-state KLs need of the behaviour policies, cached until the bank grows.

    With q_t = π(· | s_t, θ_owner) at the M real steps: (``N x d`` Σ_t q_t ⊗ φ_t, the
    expected-action analogue of the linear statistic of :func:`_softmax_statistics`; ``N``
    Σ_t Σ_k Σ_a q log q; ``M x K x A`` log q_t). Then for any θ, with ℓ_t(θ) the log-partition
    of step t, Σ_t KL(q_t ‖ π_θ(·|s_t)) = Σ_t Σ q log q − ⟨θ, Σ_t q_t ⊗ φ_t⟩ + Σ_t ℓ_t(θ).
    """
    cached = getattr(bank, "_owner_cache", None)
    if cached is not None and cached[0] == bank.n_trajectories:
        return cast(tuple[torch.Tensor, torch.Tensor, torch.Tensor], cached[1])
    _, steps, step_owner = _softmax_statistics(policy, bank)
    k, a, f = policy.n_factors, policy.n_actions, policy.n_features
    theta = bank.theta[bank.owner[step_owner]]  # M x d
    logits = torch.einsum("mcf,mf->mc", theta.reshape(-1, k * a, f), steps)
    log_q = torch.log_softmax(logits.reshape(-1, k, a), dim=-1)
    q = log_q.exp()
    zeros = torch.zeros((bank.n_trajectories, policy.dim), dtype=torch.float64)
    expected = zeros.index_add(0, step_owner, torch.einsum("mka,mf->mkaf", q, steps).flatten(1))
    entropy = torch.zeros(bank.n_trajectories, dtype=torch.float64).index_add(
        0, step_owner, (q * log_q).sum(dim=(-1, -2))
    )
    stats = (expected, entropy, log_q)
    bank._owner_cache = (bank.n_trajectories, stats)  # type: ignore[attr-defined]
    return stats


#: Below this logit softplus(z) < 1e-300 and σ(z) would underflow: z is clamped to it.
_LOGIT_FLOOR = -690.0


class _BinaryStepSums(torch.autograd.Function):
    """Per trajectory Σ_t Σ_k softplus(z) and Σ_t Σ_k [σ(z)(z − z_q) − softplus(z)] for
    z = Δ·φ_t (``b x K x F`` weight differences, M steps), with a closed-form backward.

    d/dz of the two summands are σ(z) and σ(z)(1 − σ(z))(z − z_q), so the backward pass
    needs only σ(z) and z − z_q from the forward pass and one product with the steps,
    instead of autograd's chain of elementwise nodes over ``M x b x K`` arrays.

    Two layout choices, each measured (``benchmarks/bench_bo.py``): the steps lead
    (``M x b x K``), so the per-trajectory sums are an ``index_add`` over the leading axis
    (about 3.5x faster than over a trailing one); and softplus(z) = z − log σ(z) from the
    σ(z) the KL needs anyway (torch's float64 softplus costs three times a sigmoid), with z
    clamped at :data:`_LOGIT_FLOOR` so σ cannot underflow to 0 (below it softplus is
    < 1e-300, and so is the clamp's error).
    """

    @staticmethod
    def forward(
        ctx: Any,
        delta: torch.Tensor,
        steps: torch.Tensor,
        z_q: torch.Tensor,
        step_owner: torch.Tensor,
        n_trajectories: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, k, f = delta.shape
        z = (steps @ delta.reshape(b * k, f).T).reshape(-1, b, k)  # M x b x K
        gap = z - z_q[:, None, :]
        sigmoid = torch.sigmoid(z.clamp_(min=_LOGIT_FLOOR))
        softplus = z.sub_(torch.log(sigmoid))  # z − log σ(z), in place
        weighted = sigmoid * gap
        if k > 1:
            softplus, weighted = softplus.sum(dim=2), weighted.sum(dim=2)
        else:
            softplus, weighted = softplus[:, :, 0], weighted[:, :, 0]
        zeros = torch.zeros((n_trajectories, b), dtype=torch.float64)
        softplus_sum = zeros.index_add(0, step_owner, softplus).T
        weighted_sum = zeros.index_add(0, step_owner, weighted).T
        ctx.save_for_backward(steps, step_owner, sigmoid, gap)
        return softplus_sum, weighted_sum - softplus_sum

    @staticmethod
    def backward(
        ctx: Any, grad_softplus: torch.Tensor, grad_forward: torch.Tensor
    ) -> tuple[torch.Tensor | None, ...]:
        steps, step_owner, sigmoid, gap = ctx.saved_tensors
        per_softplus = grad_softplus.T[step_owner][:, :, None]  # M x b x 1
        per_forward = grad_forward.T[step_owner][:, :, None]
        grad_z = sigmoid * (per_softplus + per_forward * (1.0 - sigmoid) * gap)  # M x b x K
        m, b, k = grad_z.shape
        grad_delta = (grad_z.reshape(m, b * k).T @ steps).reshape(b, k, -1)
        return grad_delta, None, None, None, None


def _softmax_step_kl(
    policy: SoftmaxPolicy, bank: TrajectoryBank, theta: torch.Tensor
) -> torch.Tensor:
    """``b x d`` → ``b x N x 3``: per trajectory, Σ_t log π(a_t|s_t, θ), Σ_t KL(π_θ ‖ π_j)(s_t)
    and Σ_t KL(π_j ‖ π_θ)(s_t), π_j the trajectory's own (behaviour) policy.

    The log-likelihood and the reverse sum are linear statistics plus Σ_t ℓ_t(θ) (see
    :func:`_softmax_owner_statistics`); only the forward sum needs π_θ at every step. Two
    actions use the Bernoulli form KL = p(z − z_q) − softplus(z) + softplus(z_q) in the logit
    differences z, z_q, on ``M x b x K`` instead of ``b x K x A x M`` elements.
    """
    linear, steps, step_owner = _softmax_statistics(policy, bank)
    expected, entropy, log_q = _softmax_owner_statistics(policy, bank)
    k, a, f = policy.n_factors, policy.n_actions, policy.n_features
    b = theta.shape[0]
    zeros = torch.zeros((b, bank.n_trajectories), dtype=torch.float64)
    # Steps on the last (contiguous) axis: one GEMM (b·K·A x F) @ (F x M) for all logits.
    if a == 2:
        # Σ_t ℓ_t = ⟨θ_{·,0}, Σ_t φ_t⟩ + Σ_t softplus(z_t), z the logit difference.
        w = theta.reshape(b, k, 2, f)
        z_q, feature_sums, softplus_q = _binary_owner_sums(policy, bank)
        softplus_sum, forward_sum = _BinaryStepSums.apply(
            w[:, :, 1] - w[:, :, 0], steps, z_q, step_owner, bank.n_trajectories
        )
        partition = torch.einsum("bkf,nf->bn", w[:, :, 0], feature_sums) + softplus_sum
        forward = forward_sum + softplus_q
    else:
        logits = (theta.reshape(b * k * a, f) @ steps.T).reshape(b, k, a, -1)  # b x K x A x M
        shift = logits.detach().amax(dim=2, keepdim=True)
        log_partition = (logits - shift).exp().sum(dim=2, keepdim=True).log() + shift
        log_p = logits - log_partition
        log_q_t = log_q.permute(1, 2, 0)  # K x A x M
        partition = zeros.index_add(1, step_owner, log_partition[:, :, 0].sum(dim=1))
        forward = zeros.index_add(1, step_owner, (log_p.exp() * (log_p - log_q_t)).sum(dim=(1, 2)))
    log_lik = theta @ linear.T - partition
    reverse = entropy - theta @ expected.T + partition
    return torch.stack([log_lik, forward, reverse], dim=-1)


def _binary_owner_sums(
    policy: SoftmaxPolicy, bank: TrajectoryBank
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For the two-action form of :func:`_softmax_step_kl`, cached until the bank grows:
    ``M x K`` z_q, the behaviour policy's logit differences at the real steps, and per
    trajectory ``N x F`` Σ_t φ_t and ``N`` Σ_t Σ_k softplus(z_q,t)."""
    cached = getattr(bank, "_binary_cache", None)
    if cached is not None and cached[0] == bank.n_trajectories:
        return cast(tuple[torch.Tensor, torch.Tensor, torch.Tensor], cached[1])
    _, steps, step_owner = _softmax_statistics(policy, bank)
    log_q = _softmax_owner_statistics(policy, bank)[2]
    z_q = (log_q[..., 1] - log_q[..., 0]).contiguous()  # M x K
    n = bank.n_trajectories
    stats = (
        z_q,
        torch.zeros((n, policy.n_features), dtype=torch.float64).index_add(0, step_owner, steps),
        torch.zeros(n, dtype=torch.float64).index_add(
            0, step_owner, torch.nn.functional.softplus(z_q).sum(dim=1)
        ),
    )
    bank._binary_cache = (n, stats)  # type: ignore[attr-defined]
    return stats


def _gaussian_step_kl(
    policy: LinearGaussianPolicy, bank: TrajectoryBank, theta: torch.Tensor
) -> torch.Tensor:
    """``b x d`` → ``b x N x 3`` as :func:`_softmax_step_kl`, in closed form: with equal noise
    KL(N(Wφ, σ²I) ‖ N(W_jφ, σ²I)) = ‖(W − W_j)φ‖² / 2σ² in both directions, and its sum over
    a trajectory is ⟨(W − W_j) Σ_t φ_tφ_tᵀ, W − W_j⟩ / 2σ² (the cached Σ φφᵀ)."""
    _, _, s_phiphi, _ = _gaussian_statistics(policy, bank)
    shape = (policy.action_dim, policy.n_features)
    delta = theta.reshape(-1, 1, *shape) - bank.theta[bank.owner].reshape(1, -1, *shape)
    kl = 0.5 * torch.einsum("bndf,nfg,bndg->bn", delta, s_phiphi, delta) / policy.noise_std**2
    log_lik = _gaussian_log_likelihood(policy, bank, theta)
    return torch.stack([log_lik, kl, kl], dim=-1)


def trajectory_step_kl(
    policy: Policy,
    theta: torch.Tensor | ArrayLike,
    bank: TrajectoryBank,
    *,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per trajectory ξ of the bank: log P(ξ | θ) (policy part) and the two per-state KL sums.

    With π_j the policy that generated ξ, Σ_{t∈ξ} KL(π_θ(·|s_t) ‖ π_j(·|s_t)) and
    Σ_{t∈ξ} KL(π_j(·|s_t) ‖ π_θ(·|s_t)): the chain rule of the KL between trajectory
    densities, KL(P(ξ|θ) ‖ P(ξ|θ_j)) = E_{ξ~θ}[Σ_t KL(π_θ ‖ π_j)(s_t)] (the start-state and
    transition terms cancel, as in sec. 5.2.2), with the expectation over each step's action
    taken in closed form instead of by the sampled action. The ingredients of
    :func:`new_policy_kl`'s ``"rao-blackwell"`` estimator.

    Args:
        policy: a :class:`~bayesrl.models.policy.SoftmaxPolicy` or
            :class:`~bayesrl.models.policy.LinearGaussianPolicy` (the per-state KL needs the
            action distribution in closed form).
        theta: ``... x d`` parameters.
        bank: the trajectories.
        max_elements: chunk budget, as in :func:`trajectory_log_likelihood`.

    Returns:
        ``(log_likelihood, forward, reverse)``, each ``... x N``, differentiable in ``theta``;
        the two KL sums are non-negative and 0 at θ = θ_j.
    """
    theta = _as_theta(policy, theta)
    _check_bank(policy, bank)
    check_positive_int("max_elements", max_elements)
    flat = theta.reshape(-1, policy.dim)
    if isinstance(policy, LinearGaussianPolicy):
        out = _gaussian_step_kl(policy, bank, flat)
    elif isinstance(policy, SoftmaxPolicy):
        per_theta = (
            _softmax_statistics(policy, bank)[1].shape[0] * policy.n_factors * policy.n_actions
        )
        out = _chunked(partial(_softmax_step_kl, policy, bank), flat, per_theta, max_elements)
    else:
        raise ValueError(
            f"the per-state KL needs a SoftmaxPolicy or LinearGaussianPolicy, got "
            f"{type(policy).__name__}"
        )
    out = out.reshape(*theta.shape[:-1], bank.n_trajectories, 3)
    return out[..., 0], out[..., 1], out[..., 2]


def observed_kl(
    policy: Policy,
    bank: TrajectoryBank,
    *,
    estimator: str = "log-ratio",
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> torch.Tensor:
    """Monte-Carlo KL̂(i ‖ j) between the bank's observed policies (thesis sec. 5.2.2).

    KL̂(i ‖ j) = mean over ξ ∈ ξ_i of [log P(ξ | θ_i) − log P(ξ | θ_j)], with log P(ξ | θ_i)
    the bank's recorded ``log_likelihood``. The diagonal is exactly zero. Costs n · N · T
    log-probabilities.

    Args:
        policy: the policy class of the bank's trajectories.
        bank: n ≥ 1 observed policies.
        estimator: ``"log-ratio"`` (the thesis's, above) or ``"rao-blackwell"``: each
            trajectory's log-ratio replaced by its per-state KL sum Σ_t KL(π_i ‖ π_j)(s_t)
            (:func:`trajectory_step_kl`), non-negative and of lower variance.
        max_elements: chunk budget of :func:`trajectory_log_likelihood`.

    Returns:
        ``n x n`` float64; row i is the policy whose trajectories are averaged. Entries can
        be negative for finite samples.
    """
    if _check_estimator(estimator) == "rao-blackwell":
        # [j, ξ] = Σ_t KL(π_owner ‖ π_j)(s_t), the reverse sums of θ_j on ξ
        log_ratio = trajectory_step_kl(policy, bank.theta, bank, max_elements=max_elements)[2]
    else:
        others = trajectory_log_likelihood(policy, bank.theta, bank, max_elements=max_elements)
        # [j, ξ] = log P(ξ|θ_owner) − log P(ξ|θ_j)
        log_ratio = bank.log_likelihood[None, :] - others
    n = bank.n_policies
    sums = torch.zeros((n, n), dtype=torch.float64).index_add(1, bank.owner, log_ratio)
    kl = (sums / bank.counts).T
    return kl.masked_fill(torch.eye(n, dtype=torch.bool), 0.0)


def observed_divergence(
    policy: Policy,
    bank: TrajectoryBank,
    *,
    eps: float = DEFAULT_EPS,
    estimator: str = "log-ratio",
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> torch.Tensor:
    """D̂(θ_i, θ_j) = r_ε(KL̂(i‖j)) + r_ε(KL̂(j‖i)) between observed policies (sec. 5.2.2).

    Args:
        policy: the policy class of the bank's trajectories.
        bank: n ≥ 1 observed policies.
        eps: ε of the smoothed root r_ε(x) = √(max(x, 0) + ε) − √ε; 0 for the exact root.
        estimator: of the KLs, see :func:`observed_kl`.
        max_elements: chunk budget of :func:`trajectory_log_likelihood`.

    Returns:
        ``n x n`` float64, non-negative, exactly symmetric, zero diagonal.
    """
    eps = _check_eps(eps)
    kl = observed_kl(policy, bank, estimator=estimator, max_elements=max_elements)
    return _smooth_root(kl, eps) + _smooth_root(kl.T, eps)


def new_policy_kl(
    policy: Policy,
    theta: torch.Tensor | ArrayLike,
    bank: TrajectoryBank,
    *,
    estimator: str = "log-ratio",
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Importance-sampled KL estimates between new θ and each observed θ_j (sec. 5.2.2).

    With log w(ξ) = log P(ξ | θ) − log P(ξ | θ_j) over ξ ∈ ξ_j and w̃ = w / Σ_{ξ_j} w,

    - forward: KL̂(θ ‖ θ_j) = Σ_{ξ∈ξ_j} w̃(ξ) log w(ξ) (self-normalised, see the module
      docstring for why not the thesis's plain ratio);
    - reverse: KL̂(θ_j ‖ θ) = mean_{ξ∈ξ_j} −log w(ξ).

    The normalisation is a log-sum-exp within each policy's trajectories, so it is finite
    for any log-weights. At θ = θ_j, w ≡ 1 and both are 0.

    ``estimator="rao-blackwell"`` (ours) keeps the weights and replaces each trajectory's
    log w(ξ) by the conditional expectation of its steps' log-ratios given the visited states
    (:func:`trajectory_step_kl`): by the chain rule of the KL,

        KL̂(θ ‖ θ_j) = Σ_{ξ∈ξ_j} w̃(ξ) Σ_{t∈ξ} KL(π_θ ‖ π_j)(s_t),
        KL̂(θ_j ‖ θ) = (1/|ξ_j|) Σ_{ξ∈ξ_j} Σ_{t∈ξ} KL(π_j ‖ π_θ)(s_t).

    Both are non-negative, 0 only where the two policies act alike on the visited states,
    and smooth in θ (quadratic near θ_j); the reverse term is unbiased. The log-ratio
    estimator is linear in θ near θ_j and changes sign there, so with one episode per
    policy D̂(θ, θ_j) = r_ε(|log w|) has a ridge of kinks through every observed θ_j, on which
    the maximiser of expected improvement sits and along which L-BFGS-B crawls
    (docs/decisions.md). The per-state terms are also of lower variance: the sampled
    actions' noise is averaged out in closed form.

    Args:
        policy: the policy class of the bank's trajectories.
        theta: ``... x d`` new parameters.
        bank: n ≥ 1 observed policies.
        estimator: ``"log-ratio"`` (the thesis's) or ``"rao-blackwell"``, see above.
        max_elements: chunk budget of :func:`trajectory_log_likelihood`.

    Returns:
        ``(forward, reverse)``, each ``... x n`` float64, differentiable in ``theta``.
    """
    rao_blackwell = _check_estimator(estimator) == "rao-blackwell"
    if rao_blackwell:
        log_lik, step_forward, step_reverse = trajectory_step_kl(
            policy, theta, bank, max_elements=max_elements
        )
        step_forward = step_forward.reshape(-1, bank.n_trajectories)
        step_reverse = step_reverse.reshape(-1, bank.n_trajectories)
    else:
        log_lik = trajectory_log_likelihood(policy, theta, bank, max_elements=max_elements)
    log_w = (log_lik - bank.log_likelihood).reshape(-1, bank.n_trajectories)
    n, owner = bank.n_policies, bank.owner
    # Per-policy max as the log-sum-exp shift. Detached: log-sum-exp does not depend on the
    # shift, so its gradient is exact without differentiating through the max.
    shift = torch.full((log_w.shape[0], n), -math.inf, dtype=torch.float64).scatter_reduce(
        1, owner.expand_as(log_w), log_w.detach(), reduce="amax"
    )
    scaled = torch.exp(log_w - shift[:, owner])
    zeros = torch.zeros((log_w.shape[0], n), dtype=torch.float64)
    log_norm = shift + torch.log(zeros.index_add(1, owner, scaled))
    weights = torch.exp(log_w - log_norm[:, owner])
    if rao_blackwell:
        forward = zeros.index_add(1, owner, weights * step_forward)
        reverse = zeros.index_add(1, owner, step_reverse) / bank.counts
    else:
        forward = zeros.index_add(1, owner, weights * log_w)
        reverse = zeros.index_add(1, owner, -log_w) / bank.counts
    batch = log_lik.shape[:-1]
    return forward.reshape(*batch, n), reverse.reshape(*batch, n)


def new_policy_divergence(
    policy: Policy,
    theta: torch.Tensor | ArrayLike,
    bank: TrajectoryBank,
    *,
    eps: float = DEFAULT_EPS,
    estimator: str = "log-ratio",
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> torch.Tensor:
    """Importance-sampled D̂(θ, θ_j) = r_ε(KL̂(θ‖θ_j)) + r_ε(KL̂(θ_j‖θ)) (sec. 5.2.2).

    For candidate policies without trajectories, e.g. inside the expected-improvement
    search of Bayesian optimisation; only ξ_j is used for the pair (θ, θ_j).

    Args:
        policy: the policy class of the bank's trajectories.
        theta: ``... x d`` new parameters (usually ``batch x d``).
        bank: n ≥ 1 observed policies.
        eps: ε of the smoothed root r_ε(x) = √(max(x, 0) + ε) − √ε; > 0 keeps the gradient
            finite where an estimate is 0 (e.g. at θ = θ_j).
        estimator: of the KLs, see :func:`new_policy_kl`.
        max_elements: chunk budget of :func:`trajectory_log_likelihood`.

    Returns:
        ``... x n`` float64, non-negative, differentiable in ``theta``.

    >>> import numpy as np
    >>> from bayesrl.envs import MountainCarCore
    >>> from bayesrl.envs.rollout import rollout
    >>> from bayesrl.models.policy import policy_for
    >>> core = MountainCarCore(max_steps=20)
    >>> policy = policy_for(core)
    >>> rng = np.random.default_rng(0)
    >>> thetas = rng.normal(size=(3, policy.dim))
    >>> bank = TrajectoryBank.from_trajectories(
    ...     rollout(core, policy, thetas, 5, rng), core.features)
    >>> new_policy_divergence(policy, torch.zeros(4, policy.dim), bank).shape
    torch.Size([4, 3])
    >>> round(float(new_policy_divergence(policy, thetas[1], bank)[1]), 9)  # w ≡ 1 at θ_1
    0.0
    """
    eps = _check_eps(eps)
    forward, reverse = new_policy_kl(
        policy, theta, bank, estimator=estimator, max_elements=max_elements
    )
    return _smooth_root(forward, eps) + _smooth_root(reverse, eps)


def one_sided_divergences(
    policy: Policy,
    bank: TrajectoryBank,
    *,
    eps: float = DEFAULT_EPS,
    estimator: str = "log-ratio",
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> torch.Tensor:
    """``n x n`` D̂_j(θ_i): :func:`new_policy_divergence` of every observed θ_i on every ξ_j.

    The same numbers as ``new_policy_divergence(policy, bank.theta, bank)`` (without
    gradients), kept on the bank and extended when :meth:`TrajectoryBank.append` adds
    policies. Column j uses only ξ_j, so after an append only the new rows (new θ on every
    ξ) and the new columns (old θ on the new trajectories) are estimated: a BO iteration
    costs O(n·E·T) instead of O(n²·E·T). Entries may differ from a from-scratch estimate in
    the last bits (other summation order), never more.
    """
    eps = _check_eps(eps)
    _check_estimator(estimator)
    n = bank.n_policies
    caches: dict[tuple[str, float], tuple[int, int, torch.Tensor]] = getattr(
        bank, "_one_sided_cache", {}
    )
    key = (estimator, eps)
    cached = caches.get(key)
    if cached is not None and cached[:2] == (n, bank.n_trajectories):
        return cached[2]

    def estimate(theta: torch.Tensor, on: TrajectoryBank) -> torch.Tensor:
        with torch.no_grad():
            return new_policy_divergence(
                policy, theta, on, eps=eps, estimator=estimator, max_elements=max_elements
            )

    old = cached[0] if cached is not None else 0
    if cached is None or old >= n or not torch.equal(bank.theta[:old], _cached_theta(bank, old)):
        out = estimate(bank.theta, bank)
    else:
        newest = bank.policies(old)
        out = torch.empty((n, n), dtype=torch.float64)
        out[:old, :old] = cached[2]
        out[:old, old:] = estimate(bank.theta[:old], newest)
        out[old:] = estimate(bank.theta[old:], bank)
    caches[key] = (n, bank.n_trajectories, out)
    bank._one_sided_cache = caches  # type: ignore[attr-defined]
    bank._one_sided_theta = bank.theta.clone()  # type: ignore[attr-defined]
    return out


def _cached_theta(bank: TrajectoryBank, n: int) -> torch.Tensor:
    """The first ``n`` policy parameters when :func:`one_sided_divergences` last ran."""
    theta = getattr(bank, "_one_sided_theta", None)
    if theta is None or theta.shape[0] < n:
        return torch.full((n, bank.theta.shape[1]), math.nan, dtype=torch.float64)
    return cast(torch.Tensor, theta[:n])


def behaviour_embedding(
    policy: Policy, theta: torch.Tensor, features: torch.Tensor
) -> torch.Tensor:
    """E(θ), the action distributions of π_θ at the states ``features``, embedded so that
    ‖E(θ) − E(θ′)‖² is Σ_s KL(π_θ ‖ π_θ′)(s) over those states.

    - Linear-Gaussian, exactly in both directions: with equal noise the KL is
      ‖(W − W′)φ‖² / 2σ², so E(θ) = (Wφ(s) / (√2 σ))_s.
    - Softmax, to second order in π_θ′ − π_θ: KL ≈ 2 Σ_a (√π_θ(a|s) − √π_θ′(a|s))², eight
      times the squared Hellinger distance, so E(θ) = (√(2 π_θ(a|s)))_{s,a}; unlike the KL
      this is a metric at any distance. Factored controllers contribute their KLs' sum.

    A Euclidean embedding is what makes exp(−α · 2‖E(θ) − E(θ′)‖) a positive-definite
    kernel (an exponential kernel on E), see
    :class:`~bayesrl.models.return_gp.PooledBehaviourKernel`.

    Args:
        policy: the policy class.
        theta: ``... x d`` parameters.
        features: ``S x F`` φ(s) of the states.

    Returns:
        ``... x (S · A)`` embeddings (A: action components, or controllers × actions),
        differentiable in θ.
    """
    if features.ndim != 2 or features.shape[-1] != policy.n_features:
        raise ValueError(
            f"features must be S x {policy.n_features}, got shape {tuple(features.shape)}"
        )
    batch = theta.shape[:-1]
    # The policies' own θ·φ as one contraction, without their ... x S x A x F intermediate.
    if isinstance(policy, SoftmaxPolicy):
        logits = torch.einsum("...kaf,sf->...ska", policy.unflatten(theta), features)
        embedded = math.sqrt(2.0) * torch.exp(0.5 * torch.log_softmax(logits, dim=-1))
    else:
        weights = theta.reshape(*batch, policy.action_dim, policy.n_features)
        embedded = torch.einsum("...af,sf->...sa", weights, features)
        embedded = embedded / (math.sqrt(2.0) * policy.noise_std)
    return embedded.reshape(*batch, -1)
