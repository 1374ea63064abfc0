"""Q-learning with CMAC function approximation, the thesis's value-based baseline (sec. 5.3.1).

Watkins Q-learning (Watkins & Dayan 1992) with a linear action-value function over a tile
coder (Albus 1975; Sutton & Barto 1998, sec. 8.3.2 and 8.4): Q(s, a) = Σ_i w[tile_i(s), a]
with one active tile per tiling. The agent acts ε-greedily and anneals ε after every step, as
the thesis describes; it recommends the greedy policy of its current Q.

Action sets: ``Discrete(n)`` uses its n actions, ``MultiDiscrete`` every joint action (8 for
the planar arm's three binary joints) and a ``Box`` a grid of levels per component
(:attr:`QCMACSettings.box_actions`, default {−1, 0, +1} for cart-pole's force).

The tile coder covers a box of observations per domain, the core's
:meth:`~bayesrl.envs.core.BatchedCore.observation_box`. The thesis says only that the
discretisation "was chosen to give robust convergence to good solutions"; the ranges and the
default resolution are ours.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bayesrl.policies.learners import Checkpoint, PolicySearchProblem
from bayesrl.policies.tile_coding import OFFSET_MODES, TileCoder
from bayesrl.utils import (
    FloatArray,
    check_choice,
    check_nonnegative,
    check_positive,
    check_positive_int,
)


@dataclass(frozen=True)
class QCMACSettings:
    """Settings of :func:`q_cmac`.

    Defaults are ours, chosen on mountain car and checked on cart-pole against the thesis's
    report of its Q-learning (docs/decisions.md).
    """

    n_tilings: int = 8
    """Number of tilings of the CMAC."""
    n_tiles: int = 8
    """Tiles per observation dimension across its range."""
    offsets: Literal["asymmetric", "uniform"] = "asymmetric"
    """Tiling displacement, ``"asymmetric"`` or ``"uniform"`` (see :class:`TileCoder`)."""
    memory_size: int = 2**18
    """Weights per action when the full tile grid is larger (its tiles are then hashed).

    With the defaults the planar arm's 8-D and the bicycle's 5-D grids are hashed into this
    many weights; smaller grids are stored in full."""
    learning_rate: float = 0.5
    """Fraction of the TD error removed at the visited (s, a) per update.

    Each of its ``n_tilings`` active weights moves by ``learning_rate / n_tilings`` times the
    TD error."""
    discount: float = 1.0
    """γ of the Q-learning target r + γ max_a′ Q(s′, a′), in [0, 1]."""
    epsilon: float = 0.1
    """Initial exploration rate ε of the ε-greedy behaviour policy."""
    epsilon_decay: float = 0.999
    """Factor applied to ε after every step (ε_{t+1} = max(ε_min, ε_t · decay)), in (0, 1]."""
    epsilon_min: float = 0.0
    """Final exploration rate, the floor of the annealed ε."""
    initial_value: float = 0.0
    """Initial Q(s, a) everywhere; optimistic when above the achievable returns.

    0 is optimistic for the −1-per-step tasks, which drives systematic exploration of
    unvisited states."""
    box_actions: tuple[float, ...] = (-1.0, 0.0, 1.0)
    """Levels per component of a ``Box`` action space (cart-pole's force F·a with a ∈ these)."""
    low: tuple[float, ...] | None = None
    """Lower bounds of the tile coder per observation component; None: the observation box.

    ``None`` uses the core's :meth:`~bayesrl.envs.core.BatchedCore.observation_box`."""
    high: tuple[float, ...] | None = None
    """Upper bounds, as ``low``."""

    def __post_init__(self) -> None:
        check_positive_int("n_tilings", self.n_tilings)
        check_positive_int("n_tiles", self.n_tiles)
        check_choice("offsets", self.offsets, OFFSET_MODES)
        check_positive_int("memory_size", self.memory_size)
        check_positive("learning_rate", self.learning_rate)
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"discount must lie in [0, 1], got {self.discount!r}")
        for name in ("epsilon", "epsilon_min"):
            value = check_nonnegative(name, getattr(self, name))
            if value > 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value!r}")
        if self.epsilon_min > self.epsilon:
            raise ValueError(
                f"epsilon_min must not exceed epsilon ({self.epsilon!r}), got {self.epsilon_min!r}"
            )
        if not 0.0 < self.epsilon_decay <= 1.0:
            raise ValueError(f"epsilon_decay must lie in (0, 1], got {self.epsilon_decay!r}")
        if not np.isfinite(self.initial_value):
            raise ValueError(f"initial_value must be finite, got {self.initial_value!r}")
        if len(self.box_actions) == 0 or not np.all(np.isfinite(self.box_actions)):
            raise ValueError(f"box_actions must be non-empty and finite, got {self.box_actions!r}")
        if (self.low is None) != (self.high is None):
            raise ValueError("low and high must be given together")


def action_set(space: spaces.Space[Any], box_actions: tuple[float, ...]) -> NDArray[Any]:
    """The finite action set Q-learning chooses from, as a table of env actions.

    Args:
        space: the core's action space.
        box_actions: levels per component of a ``Box`` space (each within its bounds).

    Returns:
        ``n_actions x ...``: row b is action b in the core's batched format (``Discrete``:
        integers; ``MultiDiscrete``: every joint action in C order; ``Box``: the grid of
        ``box_actions`` levels over the components, in C order).
    """
    if isinstance(space, spaces.Discrete):
        return np.arange(int(space.start), int(space.start + space.n), dtype=np.int64)
    if isinstance(space, spaces.MultiDiscrete):
        nvec = space.nvec.reshape(-1)
        joint = np.stack(np.unravel_index(np.arange(int(np.prod(nvec))), nvec), axis=-1)
        return joint.reshape(-1, *space.shape).astype(np.int64)
    if isinstance(space, spaces.Box):
        levels = np.asarray(box_actions, dtype=np.float64)
        low, high = space.low.reshape(-1), space.high.reshape(-1)
        if np.any(levels[:, None] < low) or np.any(levels[:, None] > high):
            raise ValueError(
                f"box_actions must lie within the action box [{low.tolist()}, {high.tolist()}], "
                f"got {list(box_actions)}"
            )
        k = low.size
        grid = np.stack(np.unravel_index(np.arange(levels.size**k), (levels.size,) * k), axis=-1)
        return levels[grid].reshape(-1, *space.shape)
    raise ValueError(f"no finite action set for action space {space!r}")


@dataclass(frozen=True)
class TileQFunction:
    """A linear action-value function over binary tile features.

    Q(s, a) = Σ_i weights[tile_i(s), a] over the ``n_tilings`` active tiles of s.

    Attributes:
        coder: the tile coder of the observations.
        weights: ``coder.n_features x n_actions``, updated in place by :meth:`td_update`.
    """

    coder: TileCoder
    weights: FloatArray

    def values(self, tiles: NDArray[np.int64]) -> FloatArray:
        """Q(s, ·) from active tiles: ``... x n_tilings`` → ``... x n_actions``.

        A tile that occurs twice (a hash collision) counts twice, consistently with
        :meth:`td_update`.
        """
        return self.weights[tiles].sum(axis=-2)

    def greedy(self, tiles: NDArray[np.int64], rng: np.random.Generator) -> NDArray[np.int64]:
        """argmax_a Q(s, a) with ties broken uniformly at random: ``...`` action indices.

        Random tie-breaking matters at unvisited states, where every action has the initial
        value; always taking the first would bias exploration towards action 0.
        """
        q = self.values(tiles)
        best = q == q.max(axis=-1, keepdims=True)
        return np.argmax(np.where(best, rng.random(q.shape), -1.0), axis=-1)

    def td_update(
        self, tiles: NDArray[np.int64], action: int, target: float, step_size: float
    ) -> float:
        """One semi-gradient step towards ``target`` at (s, a); returns the TD error δ.

        δ = target − Q(s, a); every active weight of action a moves by ``step_size`` · δ.

        Args:
            tiles: ``n_tilings`` active tiles of s.
            action: index of a.
            target: the Q-learning target r + γ max_a′ Q(s′, a′) (or r at a terminal s′).
            step_size: change per weight per unit of TD error.
        """
        delta = float(target - self.weights[tiles, action].sum())
        np.add.at(self.weights[:, action], tiles, step_size * delta)
        return delta

    def copy(self) -> TileQFunction:
        """A snapshot whose weights later updates do not touch."""
        return TileQFunction(self.coder, self.weights.copy())


@dataclass(frozen=True)
class GreedyController:
    """The greedy policy of a Q function, as a :data:`~bayesrl.policies.learners.Controller`.

    Attributes:
        q: the action values (a snapshot).
        actions: ``n_actions x ...`` env actions, row b for action index b.
    """

    q: TileQFunction
    actions: NDArray[Any]

    def values(self, obs: FloatArray) -> FloatArray:
        """Q(s, ·) for ``n x obs_dim`` observations: ``n x n_actions``."""
        return self.q.values(self.q.coder(obs))

    def __call__(self, obs: FloatArray, rng: np.random.Generator) -> NDArray[Any]:
        """Greedy env actions for ``n x obs_dim`` observations (ties broken with ``rng``)."""
        return self.actions[self.q.greedy(self.q.coder(obs), rng)]


def tile_coder(problem: PolicySearchProblem, settings: QCMACSettings) -> TileCoder:
    """The CMAC of ``settings`` on ``problem``'s observations (hashed past ``memory_size``)."""
    if settings.low is None or settings.high is None:
        low, high = problem.core.observation_box()
    else:
        low, high = np.asarray(settings.low), np.asarray(settings.high)
    obs_dim = problem.core.observation_space.shape[0]
    if low.size != obs_dim or high.size != obs_dim:
        raise ValueError(
            f"low and high must have {obs_dim} entries (the observation size), "
            f"got {low.size} and {high.size}"
        )
    full = TileCoder(low, high, settings.n_tilings, settings.n_tiles, settings.offsets)
    if full.n_features <= settings.memory_size:
        return full
    return TileCoder(
        low, high, settings.n_tilings, settings.n_tiles, settings.offsets, settings.memory_size
    )


@dataclass(frozen=True)
class QEpisode:
    """One real episode of :func:`q_learning_episode`.

    Attributes:
        observations: ``(T+1) x obs_dim`` observations s_0 … s_T.
        actions: ``T`` indices into the action set.
        rewards: ``T`` rewards.
        terminated: whether s_T is terminal (not a time-limit cut).
        ret: Σ_t γ^t r_t with γ = ``problem.gamma``.
        epsilon: ε after the episode's annealing steps.
    """

    observations: FloatArray
    actions: NDArray[np.int64]
    rewards: FloatArray
    terminated: bool
    ret: float
    epsilon: float

    @property
    def steps(self) -> int:
        return len(self.actions)


def q_learning_episode(
    problem: PolicySearchProblem,
    q: TileQFunction,
    actions: NDArray[Any],
    settings: QCMACSettings,
    epsilon: float,
    rng: np.random.Generator,
) -> QEpisode:
    """One ε-greedy episode on one system of ``problem.core``, updating ``q`` after every step.

    The update moves Q(s, a) towards r + γ max_a′ Q(s′, a′), or r where s′ is terminal; ε is
    annealed after every step. Shared by :func:`q_cmac` and DYNA-Q's real steps.
    """
    core, coder = problem.core, q.coder
    step_size = settings.learning_rate / coder.n_tilings
    state = core.reset(1, rng)
    observations = [core.observe(state)[0].copy()]
    taken: list[int] = []
    rewards: list[float] = []
    tiles = coder(observations[0])
    ret, discount, terminal = 0.0, 1.0, False
    while len(taken) < problem.max_steps and not terminal:
        if rng.random() < epsilon:
            a = int(rng.integers(len(actions)))
        else:
            a = int(q.greedy(tiles, rng))
        result = core.step(state, actions[a : a + 1], rng)
        state = result.state
        observations.append(core.observe(state)[0].copy())
        next_tiles = coder(observations[-1])
        reward, terminal = float(result.reward[0]), bool(result.terminated[0])
        target = reward if terminal else reward + settings.discount * q.values(next_tiles).max()
        q.td_update(tiles, a, target, step_size)
        epsilon = max(settings.epsilon_min, epsilon * settings.epsilon_decay)
        taken.append(a)
        rewards.append(reward)
        ret += discount * reward
        discount *= problem.gamma
        tiles = next_tiles
    return QEpisode(
        np.array(observations), np.array(taken, dtype=np.int64), np.array(rewards),
        terminal, ret, epsilon,
    )  # fmt: skip


def q_cmac(
    problem: PolicySearchProblem, settings: QCMACSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """Watkins Q-learning (Watkins & Dayan 1992) with a CMAC (Albus 1975) and ε-greedy search.

    One system of ``problem.core`` is stepped at a time, each episode up to
    ``problem.max_steps`` steps. After every step (s, a, r, s′) the weights of a move towards

        r + γ max_a′ Q(s′, a′)   (s′ not terminal, also when the time limit cuts the
                                  episode: the state has not ended, only our view of it)
        r                        (s′ terminal: goal or failure)

    and ε is annealed. The next action is chosen with the updated weights. ``problem``'s
    policy class is not used: the policy is greedy in Q. A checkpoint follows every episode,
    with the greedy policy of a snapshot of Q; its ``info`` holds the episode's return
    Σ_t γ^t r_t (``problem.gamma``), its length and the current ε.

    Args:
        problem: the task; ``problem.episodes`` episodes are run.
        settings: the learner's settings.
        rng: every random choice (start states, exploration, ties, dynamics).

    Yields:
        One :class:`~bayesrl.policies.learners.Checkpoint` per episode; its controller is a
        :class:`GreedyController`.
    """
    core = problem.core
    actions = action_set(core.action_space, settings.box_actions)
    coder = tile_coder(problem, settings)
    weights = np.full((coder.n_features, len(actions)), settings.initial_value / coder.n_tilings)
    q = TileQFunction(coder, weights)
    epsilon = settings.epsilon

    for episode in range(1, problem.episodes + 1):
        run = q_learning_episode(problem, q, actions, settings, epsilon, rng)
        epsilon = run.epsilon
        info = {"return": run.ret, "steps": float(run.steps), "epsilon": epsilon}
        yield Checkpoint(episode, GreedyController(q.copy(), actions), info)
