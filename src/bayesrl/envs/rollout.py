"""The roll-out engine: batched episodes of policies and controllers on a batched core.

:func:`rollout` simulates ``n_episodes`` trajectories for each of P parameter vectors in one
batch of P·n systems and returns a :class:`Trajectories` record: the data every model family
of the library consumes (returns for the return GP, action log-probabilities for the
behaviour-based kernel and importance sampling, transitions for learned linear models,
trajectory pairs for preference queries). :func:`simulate` is the engine behind it and runs
any controller; :func:`run_controller` and :func:`evaluate` run a :data:`Controller`;
:class:`FixedStartCore` with :func:`rollout_from` / :func:`controller_from` start episodes
from chosen states (the K-step trajectories of preference queries, ch. 6).

The engine needs of a policy class only what :class:`ParametricPolicy` names; the thesis's
classes (:mod:`bayesrl.models.policy`) provide it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from bayesrl.envs.core import BatchedCore, Controller, CoreWrapper
from bayesrl.utils import FloatArray, check_positive_int


class ParametricPolicy(Protocol):
    """What the engine needs of a parametric policy class π_θ (``d`` parameters).

    Satisfied by :class:`~bayesrl.models.policy.SoftmaxPolicy` and
    :class:`~bayesrl.models.policy.LinearGaussianPolicy`.
    """

    @property
    def dim(self) -> int:
        """The number of parameters d."""
        ...

    @property
    def n_features(self) -> int:
        """The length of φ(s) the policy acts on."""
        ...

    def sample(self, theta: FloatArray, phi: FloatArray, rng: np.random.Generator) -> Any:
        """Actions for parameters ``... x d`` and features ``... x n_features``."""
        ...

    def env_action(self, actions: Any) -> Any:
        """The actions passed to the environment."""
        ...

    def log_prob(self, theta: Any, phi: Any, actions: Any) -> Any:
        """log π(a | s, θ)."""
        ...


@dataclass(frozen=True)
class Trajectories:
    """A batch of B episodes of at most T steps, aligned on a common time axis.

    Step t of episode b is real when ``mask[b, t]``; an episode of length L has
    ``mask[b, :L]`` true and the rest false. Entries past an episode's end hold fixed filler,
    never stale data: the final observation repeated, zero actions, rewards and log-probs.

    Attributes:
        observations: ``B x (T+1) x obs_dim``; ``observations[b, t]`` is s_t.
        actions: ``B x T`` (discrete), ``B x T x k`` (factored or continuous) as sampled.
        rewards: ``B x T``, r_t received after a_t.
        log_probs: ``B x T``, log P(a_t | s_t, θ) under the behaviour policy.
        mask: ``B x T`` booleans, true for real steps.
        terminated: ``B``, true where the episode ended in a terminal state (goal or failure)
            rather than at the horizon.
        theta: ``P x d`` the parameter vectors that generated the batch.
        theta_index: ``B``, the row of ``theta`` behind each episode.
    """

    observations: FloatArray
    actions: NDArray[Any]
    rewards: FloatArray
    log_probs: FloatArray
    mask: NDArray[np.bool_]
    terminated: NDArray[np.bool_]
    theta: FloatArray
    theta_index: NDArray[np.int64]

    def __post_init__(self) -> None:
        b, t = self.rewards.shape
        checks = {
            "observations": (self.observations.shape[:2], (b, t + 1)),
            "actions": (self.actions.shape[:2], (b, t)),
            "log_probs": (self.log_probs.shape, (b, t)),
            "mask": (self.mask.shape, (b, t)),
            "terminated": (self.terminated.shape, (b,)),
            "theta_index": (self.theta_index.shape, (b,)),
        }
        for name, (got, expected) in checks.items():
            if tuple(got) != expected:
                raise ValueError(f"{name} has shape {tuple(got)}, expected {expected}")

    @property
    def n_episodes(self) -> int:
        """B, the number of episodes."""
        return int(self.rewards.shape[0])

    @property
    def lengths(self) -> NDArray[np.int64]:
        """``B`` episode lengths (number of actions taken)."""
        return self.mask.sum(axis=1)

    def returns(self, gamma: float = 1.0) -> FloatArray:
        """``B`` returns Σ_t γ^t r_t of each episode (thesis sec. 2.1.1)."""
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {gamma!r}")
        discount = gamma ** np.arange(self.rewards.shape[1])
        return (self.rewards * discount).sum(axis=1)

    def mean_returns(self, gamma: float = 1.0) -> FloatArray:
        """``P`` Monte-Carlo estimates η̂(θ_p): the mean return of each parameter vector."""
        sums = np.bincount(self.theta_index, self.returns(gamma), minlength=len(self.theta))
        counts = np.bincount(self.theta_index, minlength=len(self.theta))
        return sums / counts

    def trajectory_log_probs(self) -> FloatArray:
        """``B`` Σ_t log P(a_t | s_t, θ): the policy part of log P(ξ | θ) (sec. 5.2.2)."""
        return self.log_probs.sum(axis=1)


#: ``act(rows, obs, rng) -> (actions, env_actions, log_probs)`` for the live systems ``rows``.
ActFn = Callable[
    [NDArray[np.int64], FloatArray, np.random.Generator],
    tuple[NDArray[Any], NDArray[Any], FloatArray],
]


def rollout(
    core: BatchedCore,
    policy: ParametricPolicy,
    theta: FloatArray,
    n_episodes: int,
    rng: np.random.Generator,
    horizon: int | None = None,
) -> Trajectories:
    """Simulate ``n_episodes`` episodes for each parameter vector, all in one batch.

    Args:
        core: the environment's batched core.
        policy: a policy class on ``core.features``, e.g.
            :class:`~bayesrl.models.policy.SoftmaxPolicy`.
        theta: ``d`` or ``P x d`` parameter vectors.
        n_episodes: episodes per parameter vector.
        rng: the only source of randomness (start states, actions, dynamics noise).
        horizon: maximum steps per episode; default ``core.max_steps``.

    Returns:
        :class:`Trajectories` with B = P · n_episodes episodes, the episodes of θ_p in rows
        ``p * n_episodes`` to ``(p + 1) * n_episodes - 1``. T is the longest episode.

    >>> import numpy as np
    >>> from bayesrl.envs import MountainCarCore
    >>> from bayesrl.models.policy import SoftmaxPolicy
    >>> core = MountainCarCore()
    >>> policy = SoftmaxPolicy(n_features=core.n_features, n_actions=2)
    >>> traj = rollout(core, policy, np.zeros((3, policy.dim)), 4, np.random.default_rng(0))
    >>> traj.n_episodes, traj.theta.shape
    (12, (3, 16))
    """
    n_episodes = check_positive_int("n_episodes", n_episodes)
    if policy.n_features != core.n_features:
        raise ValueError(
            f"policy.n_features must equal the core's {core.n_features} features, "
            f"got {policy.n_features}"
        )
    thetas = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    if thetas.ndim != 2 or thetas.shape[1] != policy.dim:
        raise ValueError(
            f"theta must have shape (d,) or (P, d) with d={policy.dim}, got {np.shape(theta)}"
        )
    theta_index = np.repeat(np.arange(len(thetas)), n_episodes)

    def act(
        rows: NDArray[np.int64], obs: FloatArray, rng: np.random.Generator
    ) -> tuple[NDArray[Any], NDArray[Any], FloatArray]:
        live_theta = thetas[theta_index[rows]]
        phi = core.features(obs)
        a = policy.sample(live_theta, phi, rng)
        return a, policy.env_action(a), policy.log_prob(live_theta, phi, a)

    return simulate(core, act, len(theta_index), rng, horizon, thetas, theta_index)


#: ``on_step(t, rows, actions, rewards, log_probs, obs, terminated)``, called by
#: :func:`step_episodes` after step t of the live systems ``rows``: their recorded actions,
#: rewards, log-probabilities and terminal flags, and the observations of *every* system
#: (``batch x obs_dim``; finished systems keep their last observation).
StepFn = Callable[
    [int, NDArray[np.int64], NDArray[Any], FloatArray, FloatArray, FloatArray, NDArray[np.bool_]],
    None,
]


def step_episodes(
    core: BatchedCore,
    act: ActFn,
    batch: int,
    rng: np.random.Generator,
    horizon: int,
    on_step: StepFn,
    validate: bool = True,
) -> tuple[FloatArray, FloatArray]:
    """The engine's loop: step ``batch`` episodes of ``act`` on ``core`` until all end.

    Draws from ``rng`` in a fixed order: ``core.reset`` for all systems, then at every step
    the controller's draws and the core's noise for the systems still running. Systems that
    finish are no longer stepped; ``on_step`` sees each step's outcome (what to keep is its
    business: :func:`simulate` keeps everything, a model roll-out only the returns).
    ``validate=False`` skips :meth:`~bayesrl.envs.core.BatchedCore.validate_action`, for
    controllers whose actions are valid by construction (a policy class's ``env_action``).

    Returns:
        The first and the last observations of every system, each ``batch x obs_dim``.
    """
    state = core.reset(batch, rng)
    obs = np.array(core.observe(state), dtype=np.float64)
    first = obs.copy()
    rows = np.arange(batch)
    for t in range(horizon):
        if rows.size == 0:
            break
        # While every system runs, whole arrays stand in for their row selections.
        full = rows.size == batch
        a, env_a, logp = act(rows, obs if full else obs[rows], rng)
        if validate:
            env_a = core.validate_action(env_a, rows.size)
        result = core.step(state if full else state[rows], env_a, rng)
        if full:
            state = result.state
            obs = np.array(core.observe(state), dtype=np.float64)
        else:
            state[rows] = result.state
            obs[rows] = core.observe(result.state)
        on_step(t, rows, a, result.reward, logp, obs, result.terminated)
        if result.terminated.any():
            rows = rows[~result.terminated]
    return first, obs


def simulate(
    core: BatchedCore,
    act: ActFn,
    batch: int,
    rng: np.random.Generator,
    horizon: int | None = None,
    theta: FloatArray | None = None,
    theta_index: NDArray[np.int64] | None = None,
) -> Trajectories:
    """Run ``batch`` episodes of any controller ``act`` on ``core``; :func:`rollout`'s engine.

    ``act(rows, obs, rng)`` receives the indices of the systems still running and their
    observations and returns the recorded actions, the actions passed to the core and their
    log-probabilities (zeros for a deterministic controller). Systems that finish are no
    longer stepped (:func:`step_episodes`). ``theta``/``theta_index`` label the episodes
    (default: one empty parameter vector for all).
    """
    batch = check_positive_int("batch", batch)
    horizon = core.max_steps if horizon is None else check_positive_int("horizon", horizon)
    theta = np.zeros((1, 0)) if theta is None else theta
    theta_index = np.zeros(batch, dtype=np.int64) if theta_index is None else theta_index

    recorder = _Recorder(batch, horizon)
    first, _ = step_episodes(core, act, batch, rng, horizon, recorder)
    return recorder.trajectories(first, theta, theta_index)


class _Recorder:
    """:func:`simulate`'s ``on_step``: every step into ``batch x horizon`` arrays."""

    def __init__(self, batch: int, horizon: int) -> None:
        self.batch, self.horizon, self.steps = batch, horizon, 0
        self.rewards = np.zeros((batch, horizon))
        self.log_probs = np.zeros((batch, horizon))
        self.mask = np.zeros((batch, horizon), dtype=bool)
        self.terminated = np.zeros(batch, dtype=bool)
        self.actions: NDArray[Any] | None = None
        self.observations: FloatArray | None = None

    def __call__(
        self,
        t: int,
        rows: NDArray[np.int64],
        actions: NDArray[Any],
        rewards: FloatArray,
        log_probs: FloatArray,
        obs: FloatArray,
        terminated: NDArray[np.bool_],
    ) -> None:
        if self.actions is None or self.observations is None:
            shape = (self.batch, self.horizon)
            self.actions = np.zeros((*shape, *actions.shape[1:]), dtype=actions.dtype)
            self.observations = np.empty((self.batch, self.horizon + 1, obs.shape[1]))
        self.steps = t + 1
        self.observations[:, t + 1] = obs
        self.actions[rows, t] = actions
        self.rewards[rows, t] = rewards
        self.log_probs[rows, t] = log_probs
        self.mask[rows, t] = True
        self.terminated[rows] = terminated

    def trajectories(
        self, first: FloatArray, theta: FloatArray, theta_index: NDArray[np.int64]
    ) -> Trajectories:
        assert self.actions is not None and self.observations is not None
        self.observations[:, 0] = first
        steps = self.steps
        return Trajectories(
            observations=self.observations[:, : steps + 1],
            actions=self.actions[:, :steps],
            rewards=self.rewards[:, :steps],
            log_probs=self.log_probs[:, :steps],
            mask=self.mask[:, :steps],
            terminated=self.terminated,
            theta=theta,
            theta_index=theta_index,
        )


def run_controller(
    core: BatchedCore,
    controller: Controller,
    n_episodes: int,
    rng: np.random.Generator,
    horizon: int | None = None,
) -> Trajectories:
    """``n_episodes`` episodes of ``controller`` in one batch (log-probabilities recorded 0)."""

    def act(
        rows: NDArray[np.int64], obs: FloatArray, rng: np.random.Generator
    ) -> tuple[NDArray[Any], NDArray[Any], FloatArray]:
        a = controller(obs, rng)
        return a, a, np.zeros(len(rows))

    return simulate(core, act, n_episodes, rng, horizon)


def evaluate(
    core: BatchedCore,
    controller: Controller,
    n_episodes: int,
    rng: np.random.Generator,
    horizon: int | None = None,
    gamma: float = 1.0,
) -> float:
    """Mean return of ``n_episodes`` fresh episodes of ``controller``, in one batch."""
    return float(run_controller(core, controller, n_episodes, rng, horizon).returns(gamma).mean())


class FixedStartCore(CoreWrapper):
    """A core whose ``reset`` returns given start states: roll-outs from chosen states.

    The roll-out engine draws start states from ``core.reset``; queries start from states of
    P̂0 (sec. 6.3), so this wrapper hands ``starts`` (``B x state_dim``, one per system) to
    it and delegates everything else to ``core``.
    """

    def __init__(self, core: BatchedCore, starts: FloatArray, max_steps: int) -> None:
        super().__init__(core, max_steps)
        self.starts = np.asarray(starts, dtype=np.float64)

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        if n != len(self.starts):
            raise ValueError(f"FixedStartCore holds {len(self.starts)} start states, asked {n}")
        return self.starts.copy()


def pad_trajectories(traj: Trajectories, K: int) -> Trajectories:
    """``traj`` with its time axis padded to exactly K steps (episodes that all ended early).

    Padding repeats the final observation and adds masked, zero actions and log-probs, the
    engine's own filler convention.
    """
    t = traj.rewards.shape[1]
    if t == K:
        return traj
    extra = K - t
    obs = np.concatenate([traj.observations, np.repeat(traj.observations[:, -1:], extra, 1)], 1)
    act = np.concatenate(
        [
            traj.actions,
            np.zeros((len(traj.actions), extra, *traj.actions.shape[2:]), traj.actions.dtype),
        ],
        1,
    )
    zeros = np.zeros((traj.n_episodes, extra))
    return Trajectories(
        observations=obs,
        actions=act,
        rewards=np.concatenate([traj.rewards, zeros], 1),
        log_probs=np.concatenate([traj.log_probs, zeros], 1),
        mask=np.concatenate([traj.mask, zeros.astype(bool)], 1),
        terminated=traj.terminated,
        theta=traj.theta,
        theta_index=traj.theta_index,
    )


def rollout_from(
    core: BatchedCore,
    policy: ParametricPolicy,
    thetas: FloatArray,
    starts: FloatArray,
    K: int,
    rng: np.random.Generator,
) -> Trajectories:
    """One K-step trajectory of π_θb from start state b, for every row b, in one batch.

    The learner's strong simulator of sec. 6.1: ``thetas`` ``B x d`` and ``starts``
    ``B x state_dim``; the result has exactly K steps (padded where episodes ended).
    """
    K = check_positive_int("K", K)
    thetas = np.atleast_2d(thetas)
    if len(thetas) != len(starts):
        raise ValueError(f"need one start state per policy, got {len(thetas)} and {len(starts)}")
    traj = rollout(FixedStartCore(core, starts, K), policy, thetas, 1, rng, K)
    return pad_trajectories(traj, K)


def controller_from(
    core: BatchedCore,
    controller: Controller,
    starts: FloatArray,
    K: int,
    rng: np.random.Generator,
) -> Trajectories:
    """One K-step trajectory of a controller ``(obs, rng) -> actions`` from each start state."""
    K = check_positive_int("K", K)
    traj = run_controller(FixedStartCore(core, starts, K), controller, len(starts), rng, K)
    return pad_trajectories(traj, K)
