"""Learned linear domain models of MBOA (Wilson 2012, sec. 5.2.3, 5.3.1): the declaration.

The model-based Bayesian optimisation algorithm (MBOA, Algorithm 11) models the transition and
reward functions as linear in features (eq. 5.4),

    s_i^t = w_i · φ(s^{t−1}, a^{t−1}),    r^t = w_r · ψ(s^{t−1}, a^{t−1}, s^t).

- :class:`LinearTransitionFeatures` and :class:`QuadraticRewardFeatures` are the generic
  feature maps φ and ψ; any callable of the same signature (:class:`TransitionFeatures`,
  :class:`RewardFeatures`) can replace them, and :func:`default_features` picks the "poor"
  (generic) or the domain's "hand"-constructed set (sec. 5.3.2).
- :class:`LinearDynamicsModel` holds the weights and the learner's start distribution;
  :class:`LearnedCore` makes it a batched core that the roll-out engine simulates.

Fitting (least squares) and model roll-outs are in :mod:`bayesrl.inference.linear_dynamics`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, cast

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bayesrl.envs.core import BatchedCore, CoreWrapper, StepResult
from bayesrl.utils import FloatArray, check_choice

FEATURE_KINDS = ("poor", "hand")


class TransitionFeatures(Protocol):
    """A transition feature map φ(s, a) of eq. 5.4, vectorised over leading batch axes."""

    def __call__(self, obs: FloatArray, actions: NDArray[Any]) -> FloatArray:
        """Features ``... x n_phi`` of observations ``... x obs_dim`` and environment actions
        (``...`` for discrete, ``... x k`` for multi-discrete or continuous)."""
        ...


class RewardFeatures(Protocol):
    """A reward feature map ψ(s, a, s′) of eq. 5.4, vectorised over leading batch axes."""

    def __call__(self, obs: FloatArray, actions: NDArray[Any], next_obs: FloatArray) -> FloatArray:
        """Features ``... x n_psi`` of a transition (s, a, s′), shapes as for φ."""
        ...


def encode_actions(action_space: spaces.Space[Any], actions: NDArray[Any]) -> FloatArray:
    """Environment actions as regression columns ``... x m``.

    ``Discrete(n)``: indicators of all but the first action (the first action is the baseline
    absorbed by the constant feature, so a full one-hot would make the design rank-deficient
    and the weights unidentifiable). ``MultiDiscrete``: the same for each controller,
    concatenated. ``Box``: the action components themselves.

    Args:
        action_space: the core's action space.
        actions: ``...`` integers (discrete), ``... x k`` (multi-discrete or box).

    Returns:
        ``... x m`` float columns: m = n − 1, Σ_k (n_k − 1) or the box's size.
    """
    a = np.asarray(actions)
    if isinstance(action_space, spaces.Discrete):
        index = a.astype(np.int64) - int(action_space.start)
        return (index[..., None] == np.arange(1, int(action_space.n))).astype(np.float64)
    if isinstance(action_space, spaces.MultiDiscrete):
        if action_space.nvec.ndim != 1:
            raise ValueError(f"multi-discrete actions must be a vector, got nvec {action_space}")
        columns = [
            (a[..., k, None] == np.arange(1, int(n))).astype(np.float64)
            for k, n in enumerate(action_space.nvec)
        ]
        return np.concatenate(columns, axis=-1)
    if isinstance(action_space, spaces.Box):
        lead = a.shape[: a.ndim - len(action_space.shape)]
        return a.astype(np.float64).reshape((*lead, int(np.prod(action_space.shape))))
    raise ValueError(f"no action encoding for action space {action_space!r}")


@dataclass(frozen=True)
class LinearTransitionFeatures:
    """The generic ("poor") transition features φ(s, a) = [1, s, u, u ⊗ s] (eq. 5.4).

    u is :func:`encode_actions` of the environment action: for discrete actions this is
    [1, s, onehot(a) ⊗ (1, s)] with the first action as baseline (each action gets its own
    intercept and linear dynamics), for continuous actions [1, s, a, a ⊗ s]. Columns are laid
    out as 1, then s_0..s_{D−1}, then u_0..u_{m−1}, then u_i s_j at 1 + D + m + i·D + j.
    Linear systems x′ = A x + B a + c are represented exactly.

    Args:
        action_space: the core's action space.
    """

    action_space: spaces.Space[Any]

    def __call__(self, obs: FloatArray, actions: NDArray[Any]) -> FloatArray:
        s = np.asarray(obs, dtype=np.float64)
        u = encode_actions(self.action_space, actions)
        lead = s.shape[:-1]
        outer = (u[..., :, None] * s[..., None, :]).reshape((*lead, -1))
        return np.concatenate([np.ones((*lead, 1)), s, u, outer], axis=-1)


@dataclass(frozen=True)
class QuadraticRewardFeatures:
    """Reward features ψ(s, a, s′) = [1, s′, s′², u] (discrete) or [1, s′, s′², u, u²] (box).

    Our choice (the thesis does not list its reward features): element-wise squares of the next
    observation, and of continuous actions, let quadratic state and action costs be fit; u is
    :func:`encode_actions` (indicators are their own squares, so discrete actions get no
    squared columns). The current observation s is not used.

    Args:
        action_space: the core's action space.
    """

    action_space: spaces.Space[Any]

    def __call__(self, obs: FloatArray, actions: NDArray[Any], next_obs: FloatArray) -> FloatArray:
        s_next = np.asarray(next_obs, dtype=np.float64)
        u = encode_actions(self.action_space, actions)
        columns = [np.ones((*s_next.shape[:-1], 1)), s_next, s_next**2, u]
        if isinstance(self.action_space, spaces.Box):
            columns.append(u**2)
        return np.concatenate(columns, axis=-1)


@dataclass(frozen=True)
class ModelFeatures:
    """The pair of feature maps of a linear domain model (eq. 5.4).

    Attributes:
        transition: φ(s, a), shared by every next-observation variable.
        reward: ψ(s, a, s′).
    """

    transition: TransitionFeatures
    reward: RewardFeatures


def default_features(core: BatchedCore, kind: str = "poor") -> ModelFeatures:
    """The library's feature maps for ``core``'s linear models (sec. 5.3.1, 5.3.2).

    Args:
        core: the domain.
        kind: ``"poor"`` for the generic :class:`LinearTransitionFeatures`, ``"hand"`` for the
            core's own :meth:`~bayesrl.envs.core.BatchedCore.hand_model_features`. Both use
            :class:`QuadraticRewardFeatures`.

    Returns:
        The transition and reward feature maps.

    Raises:
        ValueError: for an unknown ``kind``, or ``"hand"`` on a core without hand features.

    >>> from bayesrl.envs import MountainCarCore
    >>> features = default_features(MountainCarCore(), "hand")
    >>> features.transition(np.array([[-0.5, 0.0]]), np.array([1])).shape
    (1, 5)
    """
    kind = check_choice("kind", kind, FEATURE_KINDS)
    reward = QuadraticRewardFeatures(core.action_space)
    if kind == "poor":
        return ModelFeatures(LinearTransitionFeatures(core.action_space), reward)
    hand = core.hand_model_features()
    if hand is None:
        raise ValueError(
            f'kind="hand" is not defined for {type(core).__name__}: the domain has no '
            f'hand-constructed features. Use kind="poor" or pass a ModelFeatures.'
        )
    return ModelFeatures(cast(TransitionFeatures, hand), reward)


@dataclass(frozen=True)
class LinearDynamicsModel:
    """A fitted linear transition and reward model (eq. 5.4) with the learner's P̂0.

    Predicted next observations are clipped to the box [``low``, ``high``]: a poor linear
    model can be unstable (eigenvalues outside the unit circle) and diverge over hundreds of
    simulated steps; clipping keeps every roll-out, and its return, finite.

    Attributes:
        features: the feature maps φ and ψ.
        transition_weights: ``n_phi x obs_dim``; s′_i = φ(s, a) · ``transition_weights[:, i]``.
        reward_weights: ``n_psi``; r = ψ(s, a, s′) · ``reward_weights``.
        start_observations: ``n0 x obs_dim`` the observed start observations, one per episode;
            roll-outs start from them resampled uniformly (the empirical P̂0).
        low, high: ``obs_dim`` finite bounds of predicted observations.
    """

    features: ModelFeatures
    transition_weights: FloatArray
    reward_weights: FloatArray
    start_observations: FloatArray
    low: FloatArray
    high: FloatArray

    def __post_init__(self) -> None:
        weights = self.transition_weights
        if weights.ndim != 2:
            raise ValueError(f"transition_weights must be n_phi x obs_dim, got {weights.shape}")
        d = weights.shape[1]
        if self.reward_weights.ndim != 1:
            raise ValueError(f"reward_weights must be a vector, got {self.reward_weights.shape}")
        starts = self.start_observations
        if starts.ndim != 2 or starts.shape[1] != d or starts.shape[0] == 0:
            raise ValueError(f"start_observations must be n0 x {d} with n0 > 0, got {starts.shape}")
        for name in ("low", "high"):
            bound = getattr(self, name)
            if bound.shape != (d,) or not np.all(np.isfinite(bound)):
                raise ValueError(f"{name} must be {d} finite bounds, got {bound!r}")
        if np.any(self.low > self.high):
            raise ValueError(f"low must not exceed high, got low={self.low}, high={self.high}")

    @property
    def obs_dim(self) -> int:
        """The observation dimension D."""
        return int(self.transition_weights.shape[1])

    def predict(self, obs: FloatArray, actions: NDArray[Any]) -> tuple[FloatArray, FloatArray]:
        """One model step: clipped next observations and rewards (eq. 5.4).

        Args:
            obs: ``... x obs_dim`` observations.
            actions: environment actions, ``...`` or ``... x k``.

        Returns:
            ``... x obs_dim`` predicted next observations, clipped to [``low``, ``high``], and
            ``...`` predicted rewards ψ(s, a, ŝ′) · w_r on those predictions.
        """
        phi = self.features.transition(obs, actions)
        if phi.shape[-1] != self.transition_weights.shape[0]:
            raise ValueError(
                f"transition features have {phi.shape[-1]} columns, "
                f"the weights {self.transition_weights.shape[0]}"
            )
        next_obs = np.clip(phi @ self.transition_weights, self.low, self.high)
        psi = self.features.reward(obs, actions, next_obs)
        if psi.shape[-1] != self.reward_weights.shape[0]:
            raise ValueError(
                f"reward features have {psi.shape[-1]} columns, "
                f"the weights {self.reward_weights.shape[0]}"
            )
        return next_obs, psi @ self.reward_weights


class LearnedCore(CoreWrapper):
    """A fitted :class:`LinearDynamicsModel` as a batched core: the MBOA simulator.

    Transitions and rewards are the model's (eq. 5.4); the features φ(s), the terminal set
    (goal or failure), the action space and the episode cap are the task's, known to the
    designer. Episodes start from the model's observed start observations, resampled
    uniformly (the empirical P̂0); the state is the observation. Stepping draws no noise, so
    a roll-out through :func:`~bayesrl.envs.rollout.simulate` draws from the generator in
    the order a roll-out of the real task does: start indices, then the policy's noise.
    """

    def __init__(self, model: LinearDynamicsModel, task: BatchedCore) -> None:
        if model.obs_dim != task.observation_space.shape[0]:
            raise ValueError(
                f"model predicts {model.obs_dim}-dimensional observations, "
                f"the core has {task.observation_space.shape[0]}"
            )
        super().__init__(task)
        self.model = model

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        starts = self.model.start_observations
        return starts[rng.integers(len(starts), size=n)].copy()

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        next_obs, reward = self.model.predict(state, action)
        return StepResult(next_obs, reward, np.asarray(self.core.terminal(next_obs)))

    def observe(self, state: FloatArray) -> FloatArray:
        return state

    def info(self, state: FloatArray) -> dict[str, FloatArray]:
        return {}
