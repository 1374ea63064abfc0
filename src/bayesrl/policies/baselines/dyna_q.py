"""DYNA-Q with a CMAC and learned linear models, the thesis's model-based baseline (sec. 5.3.1).

DYNA-Q (Sutton 1990, "Integrated architectures for learning, planning, and reacting based on
approximating dynamic programming") interleaves three processes on one action-value function:
direct Q-learning from real experience, learning a model of the domain, and *planning*,
Q-learning updates on transitions the model simulates from previously visited states.

Wilson (2012, sec. 5.3.1) makes two changes, both kept here:

- The model is the one MBOA uses, the linear transition and reward models of eq. 5.4
  (:class:`~bayesrl.models.linear_dynamics.LinearDynamicsModel`), refitted on all real
  data after every episode. Continuous states cannot be enumerated for planning, so the
  learner keeps a dictionary of past observations and samples the states to plan from it;
  the action values over these continuous states are the CMAC of Q-CMAC
  (:mod:`bayesrl.policies.baselines.q_cmac`).
- Planning happens only between episodes, never between steps: after each real episode the
  learner performs :attr:`DynaQSettings.planning_samples` (200,000 in the thesis) simulated
  one-step updates.

The real steps are exactly those of :func:`~bayesrl.policies.baselines.q_cmac.q_cmac`
(ε-greedy actions, a Q-learning update and an ε annealing step after each), so with no planning
samples the learner reproduces Q-CMAC. Planning runs in vectorised batches,
:func:`planning_update`, an approximation of sequential updates explained there.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from bayesrl.envs.rollout import Trajectories
from bayesrl.inference.linear_dynamics import fit_linear_dynamics
from bayesrl.models.linear_dynamics import FEATURE_KINDS, default_features
from bayesrl.policies.baselines.q_cmac import (
    GreedyController,
    QCMACSettings,
    TileQFunction,
    action_set,
    q_learning_episode,
    tile_coder,
)
from bayesrl.policies.learners import Checkpoint, PolicySearchProblem
from bayesrl.utils import FloatArray, check_choice, check_integer, check_positive_int

PLANNING_ACTIONS = ("uniform", "taken")


@dataclass(frozen=True)
class DynaQSettings:
    """Settings of :func:`dyna_q`.

    The thesis gives only the number of planning samples; the CMAC, learning rate and
    exploration defaults are those of :class:`~bayesrl.policies.baselines.q_cmac.QCMACSettings`.
    """

    q: QCMACSettings = field(default_factory=QCMACSettings)
    """The action-value function, its learning rate, discount and ε-greedy exploration.

    Used alike by the real and the planning updates."""
    planning_samples: int = 200_000
    """Simulated one-step updates after each real episode (200,000 in sec. 5.3.1).

    0 turns planning off, leaving Q-CMAC."""
    planning_batch: int = 1000
    """Simulated transitions per vectorised planning update (see :func:`planning_update`).

    The last batch of an episode takes the remainder of ``planning_samples``."""
    planning_actions: Literal["uniform", "taken"] = "uniform"
    """The action of a planning sample: a uniform draw from the action set, or the one taken.

    The thesis says only that planning samples visited states from a dictionary (sec. 5.3.1).
    ``"uniform"`` asks the linear model about every action at those states, which is what a
    model that generalises over actions is for. ``"taken"`` is the literal rule of tabular
    Dyna-Q (Sutton & Barto 1998, fig. 9.4: "a random action previously taken in S"); a
    continuous state is visited once, so planning replays the real (s, a) pairs through the
    model, on the behaviour's own distribution. Planning with uniform actions is off-policy
    TD on pairs the behaviour never visits, and on the linear arm it diverges
    (docs/decisions.md, "DYNA-Q on the arm plans with the actions it took")."""
    model_features: Literal["poor", "hand"] = "poor"
    """Features of the linear model (sec. 5.3.2): poor (generic) or hand (mountain car only).

    ``"poor"`` is the generic linear set for any domain, ``"hand"`` the hand-constructed one;
    see :func:`~bayesrl.models.linear_dynamics.default_features`."""

    def __post_init__(self) -> None:
        if not isinstance(self.q, QCMACSettings):
            raise ValueError(f"q must be a QCMACSettings, got {self.q!r}")
        check_integer("planning_samples", self.planning_samples, 0)
        check_positive_int("planning_batch", self.planning_batch)
        check_choice("planning_actions", self.planning_actions, PLANNING_ACTIONS)
        check_choice("model_features", self.model_features, FEATURE_KINDS)


def planning_update(
    q: TileQFunction,
    tiles: NDArray[np.int64],
    actions: NDArray[np.int64],
    rewards: FloatArray,
    next_tiles: NDArray[np.int64],
    terminal: NDArray[np.bool_],
    discount: float,
    learning_rate: float,
) -> FloatArray:
    """One batch of Q-learning updates on simulated transitions, applied to ``q`` in place.

    Every sample j = (s, a, r, s′) gets the TD error of the weights before the batch,

        δ_j = r + γ max_a′ Q(s′, a′) − Q(s, a)    (δ_j = r − Q(s, a) if s′ is terminal).

    A sequential update moves each of the ``n_tilings`` active weights of (s, a) by
    α δ_j / n_tilings (α = ``learning_rate``). Simply summing these moves over a batch
    overshoots: c samples sharing a weight act like one step of size c α, which diverges once
    c α > 2, and a batch of 1000 samples from a few hundred visited tiles exceeds that (the
    weights blow up within one episode's planning, docs/decisions.md). So a weight touched
    c_i times instead moves by

        Δw_i = (1 − (1 − α)^c_i) / n_tilings · mean of δ_j over the c_i samples,

    which is what c_i sequential updates of one state towards a fixed target do to its value.
    With c_i = 1 this is the sequential update, so the batch equals sequential updates when
    its samples touch disjoint weights; otherwise it is a semi-synchronous approximation
    (Sutton & Barto 1998, sec. 4.5) whose targets lag by at most one batch.

    Args:
        q: the action values, updated in place.
        tiles: ``B x n_tilings`` active tiles of the sampled states s.
        actions: ``B`` action indices a.
        rewards: ``B`` rewards r.
        next_tiles: ``B x n_tilings`` active tiles of the next states s′.
        terminal: ``B`` booleans, true where s′ is terminal.
        discount: γ.
        learning_rate: α, the fraction of δ one update removes at (s, a).

    Returns:
        ``B`` TD errors δ_j before the update.
    """
    n_actions = q.weights.shape[1]
    bootstrap = np.where(terminal, 0.0, q.values(next_tiles).max(axis=-1))
    current = q.weights[tiles, actions[:, None]].sum(axis=-1)
    delta = rewards + discount * bootstrap - current
    # Flat indices into q.weights (row-major, n_features x n_actions), one per active tile.
    flat = (tiles * n_actions + actions[:, None]).ravel()
    touched, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=np.repeat(delta, tiles.shape[1]), minlength=touched.size)
    factor = (1.0 - (1.0 - learning_rate) ** counts) / tiles.shape[1]
    q.weights.reshape(-1)[touched] += factor * sums / counts
    return delta


def dyna_q(
    problem: PolicySearchProblem, settings: DynaQSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """DYNA-Q (Sutton 1990) with a CMAC, learned linear models and planning between episodes.

    Each episode runs one system of ``problem.core`` for up to ``problem.max_steps`` steps
    exactly as :func:`~bayesrl.policies.baselines.q_cmac.q_cmac` does: ε-greedy actions with
    a direct Q-learning update and an ε annealing step after every real step (DYNA-Q's
    direct reinforcement learning). After the episode:

    1. the linear model (eq. 5.4, ``settings.model_features``) is refitted from scratch on
       every real step so far, as MBOA does;
    2. ``settings.planning_samples`` simulated transitions are drawn in batches of
       ``settings.planning_batch``: states uniformly from the dictionary of past observations
       (every observation at which a real action was taken), actions uniformly from the
       action set or, with ``settings.planning_actions="taken"``, the real action taken at
       the state, (s′, r) predicted by the model, s′ terminal where ``core.terminal`` holds;
       each batch updates Q by :func:`planning_update`.

    Planning does not anneal ε, which counts real steps. ``problem``'s policy class is not
    used: the policy is greedy in Q. A checkpoint follows every episode, after its planning,
    with the greedy policy of a snapshot of Q; its ``info`` holds the real episode's return
    Σ_t γ^t r_t (``problem.gamma``), its length, the current ε and the mean |δ| of the last
    planning batch (0 without planning).

    Args:
        problem: the task; ``problem.episodes`` real episodes are run.
        settings: the learner's settings.
        rng: every random choice (start states, exploration, ties, dynamics, planning
            samples).

    Yields:
        One :class:`~bayesrl.policies.learners.Checkpoint` per episode; its controller is a
        :class:`~bayesrl.policies.baselines.q_cmac.GreedyController`.

    Raises:
        ValueError: for ``model_features="hand"`` on a domain without hand features, or bad
            tile-coder ranges, before any episode is run.
        FloatingPointError: the action values became non-finite in planning (an
            undiscounted task whose model never ends), naming the episode.
    """
    core = problem.core
    qs = settings.q
    # Fail before the first episode rather than at the first model fit.
    features = default_features(core, settings.model_features)
    actions = action_set(core.action_space, qs.box_actions)
    n_actions = len(actions)
    coder = tile_coder(problem, qs)
    q = TileQFunction(
        coder, np.full((coder.n_features, n_actions), qs.initial_value / coder.n_tilings)
    )
    epsilon = qs.epsilon
    history: list[Trajectories] = []
    visited: list[FloatArray] = []
    taken: list[NDArray[np.int64]] = []

    for episode in range(1, problem.episodes + 1):
        run = q_learning_episode(problem, q, actions, qs, epsilon, rng)
        epsilon = run.epsilon
        history.append(
            _episode_record(run.observations, actions[run.actions], run.rewards, run.terminated)
        )
        visited.append(run.observations[:-1])
        taken.append(np.asarray(run.actions, dtype=np.int64))

        mean_abs_delta = 0.0
        if settings.planning_samples > 0:
            model = fit_linear_dynamics(history, core, features)
            states = np.concatenate(visited)
            state_actions = np.concatenate(taken)
            remaining = settings.planning_samples
            while remaining > 0:
                size = min(settings.planning_batch, remaining)
                remaining -= size
                index = rng.integers(len(states), size=size)
                s = states[index]
                b = (
                    state_actions[index]
                    if settings.planning_actions == "taken"
                    else rng.integers(n_actions, size=size)
                )
                s_next, r = model.predict(s, actions[b])
                delta = planning_update(
                    q, coder(s), b, r, coder(s_next), core.terminal(s_next),
                    qs.discount, qs.learning_rate,
                )  # fmt: skip
            mean_abs_delta = float(np.abs(delta).mean())
            if not np.isfinite(q.weights).all():
                why = (
                    "planning bootstraps from the model's next states, and where the model "
                    "never predicts a terminal state an undiscounted value has no bound; set "
                    "dyna_q.q.discount below 1"
                    if qs.discount >= 1.0
                    else "off-policy TD with a function approximator can diverge at any "
                    "discount; "
                    + (
                        "plan with the actions taken (dyna_q.planning_actions=taken), or "
                        if settings.planning_actions == "uniform"
                        else ""
                    )
                    + "lower dyna_q.q.learning_rate or dyna_q.planning_samples, which on the "
                    "arm only slowed the growth"
                )
                raise FloatingPointError(
                    f"dyna-q: the action values are no longer finite after episode "
                    f"{episode}'s planning (discount {qs.discount}): {why}"
                )
        info = {
            "return": run.ret,
            "steps": float(run.steps),
            "epsilon": epsilon,
            "planning_td_error": mean_abs_delta,
        }
        yield Checkpoint(episode, GreedyController(q.copy(), actions), info)


def _episode_record(
    observations: FloatArray, env_actions: NDArray[Any], rewards: FloatArray, terminated: bool
) -> Trajectories:
    """One real episode as a batch-of-one :class:`Trajectories`, the model fit's input."""
    steps = len(rewards)
    return Trajectories(
        observations=observations[None],
        actions=env_actions[None],
        rewards=rewards[None],
        log_probs=np.zeros((1, steps)),
        mask=np.ones((1, steps), dtype=bool),
        terminated=np.array([terminated]),
        theta=np.zeros((1, 0)),
        theta_index=np.zeros(1, dtype=np.int64),
    )
