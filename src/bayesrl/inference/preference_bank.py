"""The trajectory bank of the preference likelihood (thesis ch. 6, sec. 6.2.2).

The likelihood of :mod:`bayesrl.models.preference` needs d(ξ, θ) = E_{ξ*~P(·|θ,s)} f(ξ, ξ*),
an expectation over the target policy's trajectories. The thesis estimates it by fresh
simulation inside its HMC gradient; fresh simulation makes the log-likelihood random, so a
Metropolis correction is not exact. We make it deterministic instead: for each answered
query, N trajectories ξ*_n are simulated from its start state, one by each of N proposal
policies θ_n, and d̂(ξ, θ) is the self-normalised importance-sampling estimate with the
deterministic-mixture proposal q(ξ) = (1/N) Σ_m P(ξ | θ_m) (only policy terms: start state
and transitions cancel). d̂ is smooth in θ, so gradient-based samplers apply.
:func:`build_bank` simulates the bank; :func:`simulated_dissimilarity` is the thesis's
fresh-simulation estimate, used by query selection and the reference posterior.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bayesrl.envs.core import BatchedCore
from bayesrl.envs.rollout import Trajectories, rollout_from
from bayesrl.models.policy import SoftmaxPolicy
from bayesrl.models.preference import (
    PreferenceBank,
    StateActionKernel,
    TrajectoryPreferenceQuery,
    action_vectors,
    bank_action_statistics,
    state_action_distance,
    trajectory_distance,
)
from bayesrl.utils import FloatArray, check_positive_int


def kernel_arrays(traj: Trajectories, action_table: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The states ``B x (K+1) x obs_dim`` and action vectors ``B x K x act_dim`` of ``traj``."""
    return traj.observations, action_vectors(action_table, traj.actions, traj.mask)


def policy_log_density(
    policy: SoftmaxPolicy, thetas: FloatArray, phi: FloatArray, actions: NDArray[Any], mask: Any
) -> FloatArray:
    """Σ_t log π(a_t | s_t, θ_p) for P policies and trajectories ``... x K``: ``P x ...``.

    Chunked over P so the largest intermediate stays near 2**23 elements.
    """
    thetas = np.atleast_2d(thetas)
    per = int(np.prod(phi.shape[:-1])) * policy.n_actions * policy.n_features
    chunk = max(1, 2**23 // max(per, 1))
    out = []
    for lo in range(0, len(thetas), chunk):
        th = thetas[lo : lo + chunk].reshape((-1,) + (1,) * (phi.ndim - 1) + (policy.dim,))
        out.append((policy.log_prob(th, phi, actions) * mask).sum(axis=-1))
    return np.concatenate(out, axis=0)


@dataclass(frozen=True)
class BankSpec:
    """What a bank needs to know about the domain.

    Attributes:
        core: the batched simulator (the learner's strong simulator, sec. 6.1).
        policy: the learner's softmax policy class.
        action_table: ``n_actions x act_dim`` real vector of each discrete action.
        K: query trajectory length.
        kernel: the state-action kernel of f.
    """

    core: BatchedCore
    policy: SoftmaxPolicy
    action_table: FloatArray
    K: int
    kernel: StateActionKernel = state_action_distance


def build_bank(
    spec: BankSpec,
    queries: list[TrajectoryPreferenceQuery],
    y: NDArray[np.int64],
    proposals: FloatArray,
    rng: np.random.Generator,
) -> PreferenceBank:
    """Simulate the trajectory bank of ``queries`` under ``proposals`` (``N x d``).

    Every query gets N trajectories from its start state, trajectory n by proposal θ_n, and
    log q(ξ*) = log (1/N) Σ_m P(ξ* | θ_m) (policy terms), the deterministic mixture.
    """
    q, n = len(queries), len(proposals)
    if q == 0:
        raise ValueError("build_bank needs at least one answered query")
    starts = np.repeat(np.stack([qu.start for qu in queries]), n, axis=0)
    thetas = np.tile(proposals, (q, 1))
    traj = rollout_from(spec.core, spec.policy, thetas, starts, spec.K, rng)
    phi = spec.core.features(traj.observations[:, :-1]).reshape(q, n, spec.K, -1)
    actions = traj.actions.reshape(q, n, spec.K)
    mask = traj.mask.reshape(q, n, spec.K)
    log_mix = policy_log_density(spec.policy, proposals, phi, actions, mask)  # N_m x Q x N
    log_proposal = _logmeanexp(log_mix, axis=0)
    obs, act = kernel_arrays(traj, spec.action_table)
    obs = obs.reshape(q, n, *obs.shape[1:])
    act = act.reshape(q, n, *act.shape[1:])
    obs_i = np.stack([qu.obs_i for qu in queries])[:, None]
    act_i = np.stack([qu.act_i for qu in queries])[:, None]
    obs_j = np.stack([qu.obs_j for qu in queries])[:, None]
    act_j = np.stack([qu.act_j for qu in queries])[:, None]
    return PreferenceBank(
        phi=phi,
        actions=actions.astype(np.int64),
        mask=mask,
        log_proposal=log_proposal,
        dist_i=trajectory_distance(obs_i, act_i, obs, act, spec.kernel),
        dist_j=trajectory_distance(obs_j, act_j, obs, act, spec.kernel),
        y=np.asarray(y, dtype=np.int64),
        action_stats=bank_action_statistics(spec.policy, phi, actions, mask),
    )


def _logmeanexp(x: FloatArray, axis: int) -> FloatArray:
    m = np.max(x, axis=axis, keepdims=True)
    return np.squeeze(m, axis) + np.log(np.mean(np.exp(x - m), axis=axis))


def simulated_dissimilarity(
    spec: BankSpec,
    thetas: FloatArray,
    queries: list[TrajectoryPreferenceQuery],
    n_sims: int,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray]:
    """Monte-Carlo (d(ξ_i, θ_p), d(ξ_j, θ_p)) for every policy and query: two ``P x C``.

    ``n_sims`` fresh K-step trajectories of π_θp from each query's start state (the thesis's
    estimate, sec. 6.2.2); all P · C · n_sims trajectories run in one batch.
    """
    p, c = len(thetas), len(queries)
    n_sims = check_positive_int("n_sims", n_sims)
    starts = np.stack([q.start for q in queries])
    rows_theta = np.repeat(thetas, c * n_sims, axis=0)
    rows_start = np.tile(np.repeat(starts, n_sims, axis=0), (p, 1))
    traj = rollout_from(spec.core, spec.policy, rows_theta, rows_start, spec.K, rng)
    obs, act = kernel_arrays(traj, spec.action_table)
    obs = obs.reshape(p, c, n_sims, *obs.shape[1:])
    act = act.reshape(p, c, n_sims, *act.shape[1:])
    obs_i = np.stack([q.obs_i for q in queries])[None, :, None]
    act_i = np.stack([q.act_i for q in queries])[None, :, None]
    obs_j = np.stack([q.obs_j for q in queries])[None, :, None]
    act_j = np.stack([q.act_j for q in queries])[None, :, None]
    d_i = trajectory_distance(obs_i, act_i, obs, act, spec.kernel).mean(axis=-1)
    d_j = trajectory_distance(obs_j, act_j, obs, act, spec.kernel).mean(axis=-1)
    return d_i, d_j
