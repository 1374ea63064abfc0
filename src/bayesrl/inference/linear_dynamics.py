"""Fitting learned linear domain models and rolling policies out in them (sec. 5.2.3).

MBOA (Algorithm 11) refits, after every policy evaluation, the linear transition and reward
models of :mod:`bayesrl.models.linear_dynamics` by ordinary least squares on every observed
transition (:func:`fit_linear_dynamics`); it simulates N trajectories of each candidate
policy π_θ in the learned model and uses their mean return m(D, θ) (eq. 5.2) as the mean
function of the return GP, scaled by a maximum-likelihood weight β.

- :func:`model_rollouts` / :func:`model_returns` simulate P·N systems together (eq. 5.2)
  through the roll-out engine on a :class:`~bayesrl.models.linear_dynamics.LearnedCore`.
- :func:`model_based_beta` is the closed-form maximum-likelihood β of sec. 5.2.3.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import scipy.linalg
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from bayesrl.envs.core import BatchedCore
from bayesrl.envs.rollout import FixedStartCore, ParametricPolicy, Trajectories, step_episodes
from bayesrl.models.linear_dynamics import (
    LearnedCore,
    LinearDynamicsModel,
    ModelFeatures,
    default_features,
)
from bayesrl.utils import FloatArray, check_nonnegative, check_positive_int


def fit_linear_dynamics(
    trajectories: Trajectories | Sequence[Trajectories],
    core: BatchedCore,
    features: ModelFeatures | str = "poor",
    *,
    env_action: Callable[[NDArray[Any]], NDArray[Any]] | None = None,
    ridge: float = 0.0,
    box_margin: float = 10.0,
    drop_saturated: bool = True,
) -> LinearDynamicsModel:
    """Least-squares fit of eq. 5.4 on every real step of ``trajectories``, from scratch.

    MBOA refits after every evaluation on all data (Algorithm 11, step 2); pass the whole
    history each time. Each next-observation variable and the reward are regressed on
    their features by ``numpy.linalg.lstsq`` (the minimum-norm solution if the design is
    rank-deficient), optionally with a ridge penalty λ‖w‖² on every weight.

    The prediction box is, per observation component, the observed data range widened by
    ``box_margin`` times its width on either side (a unit width for a component constant
    in the data), intersected with ``core.observation_space``. The default margin is wide
    on purpose: the box only guards against divergence, and must not stop an accurate
    model from extrapolating beyond the few states seen so far (docs/decisions.md).

    Args:
        trajectories: one :class:`~bayesrl.envs.rollout.Trajectories` or a sequence
            of them (any lengths), e.g. all episodes so far.
        core: the domain; gives the action space, the observation bounds and the default
            feature maps.
        features: a :class:`ModelFeatures`, or a kind for :func:`default_features`.
        env_action: maps recorded (sampled) actions ``n (x k)`` to what the environment
            received, e.g. ``policy.env_action``. Default: clipping to a ``Box`` action
            space (what :class:`~bayesrl.models.policy.LinearGaussianPolicy` does),
            the identity for discrete spaces.
        ridge: λ ≥ 0; 0 is ordinary least squares.
        box_margin: widening of the prediction box, in data widths (≥ 0).
        drop_saturated: leave out of the transition fit the steps whose next observation
            lies on a bound of ``core.observation_space`` (the environment clipped them, so
            they do not follow the unclipped law the linear model describes; clipping the
            predictions to the box reproduces the saturation). The reward fit uses every
            step.

    Returns:
        The fitted model.

    Raises:
        ValueError: on empty or malformed data, a bad ``ridge``/``box_margin``, or when no
            step is left to fit the transitions.
    """
    batches = [trajectories] if isinstance(trajectories, Trajectories) else list(trajectories)
    if not batches or not all(isinstance(b, Trajectories) for b in batches):
        raise ValueError(
            "trajectories must be a Trajectories or a non-empty sequence of Trajectories"
        )
    ridge = check_nonnegative("ridge", ridge)
    box_margin = check_nonnegative("box_margin", box_margin)
    model_features = default_features(core, features) if isinstance(features, str) else features

    obs_dim = int(core.observation_space.shape[0])
    obs = np.concatenate([b.observations[:, :-1][b.mask] for b in batches])
    next_obs = np.concatenate([b.observations[:, 1:][b.mask] for b in batches])
    actions = np.concatenate([b.actions[b.mask] for b in batches])
    rewards = np.concatenate([b.rewards[b.mask] for b in batches])
    starts = np.concatenate([b.observations[:, 0] for b in batches])
    if obs.shape[0] == 0:
        raise ValueError("trajectories hold no real (masked) steps to fit")
    if obs.shape[1] != obs_dim:
        raise ValueError(
            f"trajectories have {obs.shape[1]}-dimensional observations, the core {obs_dim}"
        )
    if env_action is not None:
        actions = env_action(actions)
    elif isinstance(core.action_space, spaces.Box):
        actions = np.clip(actions, core.action_space.low, core.action_space.high)

    space_low = np.asarray(core.observation_space.low, dtype=np.float64)
    space_high = np.asarray(core.observation_space.high, dtype=np.float64)
    seen = np.concatenate([starts, obs, next_obs])
    data_low, data_high = seen.min(axis=0), seen.max(axis=0)
    width = np.where(data_high > data_low, data_high - data_low, 1.0)
    low = np.maximum(data_low - box_margin * width, space_low)
    high = np.minimum(data_high + box_margin * width, space_high)

    keep = np.ones(len(obs), dtype=bool)
    if drop_saturated:
        keep = ~np.any((next_obs <= space_low) | (next_obs >= space_high), axis=1)
        if not np.any(keep):
            raise ValueError(
                "every step ends on the observation-space boundary; "
                "pass drop_saturated=False to fit them anyway"
            )
    phi = model_features.transition(obs[keep], actions[keep])
    psi = model_features.reward(obs, actions, next_obs)
    return LinearDynamicsModel(
        features=model_features,
        transition_weights=_least_squares(phi, next_obs[keep], ridge, "transition"),
        reward_weights=_least_squares(psi, rewards, ridge, "reward"),
        start_observations=starts.astype(np.float64),
        low=low,
        high=high,
    )


def _least_squares(design: FloatArray, targets: FloatArray, ridge: float, what: str) -> FloatArray:
    """argmin_w ‖design·w − targets‖² + ridge·‖w‖², via lstsq on the ridge-augmented system."""
    if not (np.all(np.isfinite(design)) and np.all(np.isfinite(targets))):
        raise ValueError(f"the {what} regression has non-finite features or targets")
    if ridge > 0.0:
        n_cols = design.shape[1]
        design = np.vstack([design, np.sqrt(ridge) * np.eye(n_cols)])
        targets = np.concatenate([targets, np.zeros((n_cols, *targets.shape[1:]))])
    weights, *_ = np.linalg.lstsq(design, targets, rcond=None)
    return np.asarray(weights, dtype=np.float64)


@dataclass(frozen=True)
class ModelRollouts:
    """N simulated episodes in the learned model for each of P parameter vectors.

    Attributes:
        returns: ``P x N`` simulated returns R̂(ξ_j) = Σ_t γ^t r̂_t.
        lengths: ``P x N`` numbers of simulated steps.
        terminated: ``P x N``, true where the episode entered the task's terminal set
            (rather than reaching the horizon).
        final_observations: ``P x N x obs_dim`` the last simulated observation.
    """

    returns: FloatArray
    lengths: NDArray[np.int64]
    terminated: NDArray[np.bool_]
    final_observations: FloatArray

    def mean_returns(self) -> FloatArray:
        """``P`` roll-out estimates m(D, θ_p) = (1/N) Σ_j R̂(ξ_j) (eq. 5.2)."""
        return np.asarray(self.returns.mean(axis=1))


class _SharedNoise:
    """Stands in for the Generator inside ``policy.sample`` under common random numbers.

    Every draw takes one block ``N x ...`` from the seeded stream, one row per roll-out index,
    and hands each live system the row of its roll-out. The noise of roll-out j at step t is
    then the same for every θ, whichever other θ share the batch and whichever systems have
    already ended, so m(θ) is a deterministic function of θ alone.
    """

    def __init__(self, rng: np.random.Generator, n_rollouts: int) -> None:
        self._rng = rng
        self._n_rollouts = n_rollouts
        self.rollout_of_row: NDArray[np.int64] = np.zeros(0, dtype=np.int64)

    def random(self, size: int | tuple[int, ...]) -> FloatArray:
        return self._rng.random(self._block(size))[self.rollout_of_row]

    def standard_normal(self, size: int | tuple[int, ...]) -> FloatArray:
        return self._rng.standard_normal(self._block(size))[self.rollout_of_row]

    def _block(self, size: int | tuple[int, ...]) -> tuple[int, ...]:
        shape = (size,) if isinstance(size, int) else tuple(size)
        if not shape or shape[0] != len(self.rollout_of_row):
            raise RuntimeError(
                f"policy drew noise of shape {shape} for {len(self.rollout_of_row)} live systems"
            )
        return (self._n_rollouts, *shape[1:])

    def __getattr__(self, name: str) -> Any:
        raise TypeError(
            "common random numbers support policies that draw with Generator.random or "
            f"Generator.standard_normal; the policy asked for Generator.{name}"
        )


def model_rollouts(
    model: LinearDynamicsModel,
    core: BatchedCore,
    policy: ParametricPolicy,
    thetas: ArrayLike,
    n_rollouts: int,
    horizon: int | None,
    rng: np.random.Generator | int,
    gamma: float = 1.0,
) -> ModelRollouts:
    """Simulate N episodes of π_θ in the learned model for every θ (sec. 5.2.3).

    All P·N systems step together through the roll-out engine
    (:func:`~bayesrl.envs.rollout.step_episodes`) on a
    :class:`~bayesrl.models.linear_dynamics.LearnedCore`: each step draws actions with
    ``policy.sample`` on ``core.features(obs)``, feeds ``policy.env_action`` of them to
    :meth:`~bayesrl.models.linear_dynamics.LinearDynamicsModel.predict`, and ends the
    episodes whose predicted observation lies in ``core.terminal``. The model learns
    transitions and rewards only; the terminal set (goal or failure) is the task's, known to
    the designer, as the episode cap is. Episodes start from the model's observed start
    observations, resampled uniformly.

    Randomness: with a ``Generator``, draws are made in exactly the order of
    :func:`~bayesrl.envs.rollout.rollout` (start indices for all P·N systems, then the
    policy's noise for the live systems at each step), so an exact model fed the same stream
    reproduces the real roll-out. With an integer seed (common random numbers), a fresh
    generator is seeded on every call and roll-out j of every θ sees the same start and the
    same action noise: m(θ) becomes a deterministic function of θ, independent of the batch
    it is evaluated in, as the acquisition optimiser needs, and differences m(θ) − m(θ′) have
    low variance.

    Args:
        model: the fitted model.
        core: the task, for the policy features φ(s) and the terminal set.
        policy: the policy class, on ``core.features``.
        thetas: ``d`` or ``P x d`` parameter vectors.
        n_rollouts: N, simulated episodes per θ.
        horizon: maximum steps per episode; ``None`` for ``core.max_steps``.
        rng: a ``numpy.random.Generator``, or a non-negative integer seed for common random
            numbers.
        gamma: discount γ in [0, 1] of the simulated returns.

    Returns:
        The simulated returns, lengths, terminal flags and final observations, ``P x N``.

    Raises:
        ValueError: naming the offending argument.
    """
    n_rollouts = check_positive_int("n_rollouts", n_rollouts)
    horizon = core.max_steps if horizon is None else check_positive_int("horizon", horizon)
    if not (isinstance(gamma, int | float | np.floating) and 0.0 <= gamma <= 1.0):
        raise ValueError(f"gamma must lie in [0, 1], got {gamma!r}")
    if policy.n_features != core.n_features:
        raise ValueError(f"policy has {policy.n_features} features, the core {core.n_features}")
    learned: BatchedCore = LearnedCore(model, core)  # raises if the dimensions disagree
    theta = np.asarray(thetas, dtype=np.float64)
    theta = theta[None] if theta.ndim == 1 else theta
    if theta.ndim != 2 or theta.shape[1] != policy.dim or theta.shape[0] == 0:
        raise ValueError(
            f"thetas must have shape (d,) or (P, d) with d={policy.dim}, got {np.shape(thetas)}"
        )

    n_theta = theta.shape[0]
    batch = n_theta * n_rollouts
    theta_index = np.repeat(np.arange(n_theta), n_rollouts)
    rollout_index = np.tile(np.arange(n_rollouts), n_theta)
    shared: _SharedNoise | None = None
    if isinstance(rng, np.random.Generator):
        noise = rng
    elif isinstance(rng, int | np.integer) and not isinstance(rng, bool) and rng >= 0:
        seeded = np.random.default_rng(int(rng))
        starts = model.start_observations
        start_index = seeded.integers(len(starts), size=n_rollouts)[rollout_index]
        learned = FixedStartCore(learned, starts[start_index], core.max_steps)
        shared = _SharedNoise(seeded, n_rollouts)
        # policy.sample only calls .random / .standard_normal, which _SharedNoise provides.
        noise = cast(np.random.Generator, shared)
    else:
        raise ValueError(f"rng must be a numpy Generator or a non-negative int seed, got {rng!r}")

    def act(
        rows: NDArray[np.int64], obs: FloatArray, _rng: np.random.Generator
    ) -> tuple[NDArray[Any], NDArray[Any], FloatArray]:
        if shared is not None:
            shared.rollout_of_row = rollout_index[rows]
        actions = policy.sample(theta[theta_index[rows]], core.features(obs), noise)
        return actions, policy.env_action(actions), np.zeros(len(rows))

    returns = np.zeros(batch)
    lengths = np.zeros(batch, dtype=np.int64)
    ended = np.zeros(batch, dtype=bool)

    def accumulate(
        t: int,
        rows: NDArray[np.int64],
        _actions: NDArray[Any],
        rewards: FloatArray,
        _log_probs: FloatArray,
        _obs: FloatArray,
        terminated: NDArray[np.bool_],
    ) -> None:
        returns[rows] += gamma**t * rewards
        lengths[rows] += 1
        ended[rows] = terminated

    # The actions are policy.env_action of the policy's own samples: valid by construction.
    _, final = step_episodes(learned, act, batch, noise, horizon, accumulate, validate=False)
    shape = (n_theta, n_rollouts)
    return ModelRollouts(
        returns=returns.reshape(shape),
        lengths=lengths.reshape(shape),
        terminated=ended.reshape(shape),
        final_observations=final.reshape((*shape, model.obs_dim)),
    )


def model_returns(
    model: LinearDynamicsModel,
    core: BatchedCore,
    policy: ParametricPolicy,
    thetas: ArrayLike,
    n_rollouts: int,
    horizon: int | None,
    rng: np.random.Generator | int,
    gamma: float = 1.0,
) -> FloatArray:
    """m(D, θ) of eq. 5.2: the mean simulated return of each θ over N model roll-outs.

    Arguments as :func:`model_rollouts` (an integer ``rng`` gives common random numbers).

    Returns:
        ``P`` roll-out estimates of the expected return.
    """
    return model_rollouts(
        model, core, policy, thetas, n_rollouts, horizon, rng, gamma
    ).mean_returns()


def model_based_beta(y: ArrayLike, m: ArrayLike, K: ArrayLike, noise: float) -> float:
    """Maximum-likelihood weight β of the model-based GP mean βm (sec. 5.2.3).

    For returns y ~ N(βm, K + σ²I) the log-likelihood is maximised at

        β = yᵀ(K + σ²I)⁻¹m / mᵀ(K + σ²I)⁻¹m.

    The thesis writes the quadratic form with K⁻¹ while its log-determinant uses K + σ²I, and
    states β = yᵀK⁻¹m / mᵀK⁻¹m; we use the covariance of the observed (noisy) returns in both
    places, which is the exact maximiser and reduces to the thesis's formula for σ² = 0.

    Args:
        y: ``n`` observed returns η(θ_i).
        m: ``n`` roll-out estimates m(D, θ_i) (eq. 5.2).
        K: ``n x n`` kernel matrix of the evaluated policies.
        noise: σ², the observation-noise *variance* (GPyTorch's ``likelihood.noise``), ≥ 0.

    Returns:
        β (unconstrained: it can be negative or exceed 1).

    Raises:
        ValueError: on shape mismatches, non-finite input, K + σ²I not positive definite, or
            m ≡ 0 (β is then not identifiable).
    """
    y_vec = _finite_vector("y", y)
    m_vec = _finite_vector("m", m)
    n = y_vec.shape[0]
    if m_vec.shape != (n,):
        raise ValueError(f"m must have the shape of y, ({n},), got {m_vec.shape}")
    k_mat = np.asarray(K, dtype=np.float64)
    if k_mat.shape != (n, n) or not np.all(np.isfinite(k_mat)):
        raise ValueError(f"K must be a finite {n} x {n} matrix, got shape {k_mat.shape}")
    if not np.allclose(k_mat, k_mat.T):
        raise ValueError("K must be symmetric")
    noise = check_nonnegative("noise", noise)
    if not np.any(m_vec):
        raise ValueError("m is identically zero, so β is not identifiable")
    try:
        factor = scipy.linalg.cho_factor(k_mat + noise * np.eye(n), lower=True)
    except np.linalg.LinAlgError as err:
        raise ValueError("K + noise·I must be positive definite") from err
    c_inv_m = scipy.linalg.cho_solve(factor, m_vec)
    denominator = float(m_vec @ c_inv_m)
    if not denominator > 0.0:
        raise ValueError("m is numerically zero under (K + noise·I)⁻¹; β is not identifiable")
    return float(y_vec @ c_inv_m) / denominator


def _finite_vector(name: str, value: ArrayLike) -> FloatArray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 1 or array.size == 0 or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be a non-empty finite vector, got shape {array.shape}")
    return array
