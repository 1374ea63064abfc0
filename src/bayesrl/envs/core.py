"""Batched simulation cores and the thin Gymnasium wrapper over them.

Every continuous-control domain of the thesis is written once, as a *batched core*: a
stateless object whose ``reset`` and ``step`` act on a leading batch axis of independent
systems and draw randomness only from a passed :class:`numpy.random.Generator`. Model
roll-outs (MBOA, ch. 5), preference queries (ch. 6) and policy evaluation simulate many
trajectories at once through the core; :class:`CoreEnv` exposes one system of the same core
as a standard Gymnasium :class:`~gymnasium.Env`, so a trajectory produced through either
path is the same for the same generator.

What this adds to Gymnasium: Gymnasium's ``VectorEnv`` steps many copies of a Python-level
``Env``; a core steps all systems in one numpy expression, and keeps the time-limit,
observation and policy features (φ(s) of the thesis) next to the dynamics.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bayesrl.utils import FloatArray

#: ``controller(obs, rng) -> actions``: ``n x obs_dim`` observations to ``n`` env actions.
#: Deterministic controllers ignore ``rng``.
Controller = Callable[[FloatArray, np.random.Generator], NDArray[Any]]


@dataclass(frozen=True)
class StepResult:
    """The outcome of one batched step.

    Attributes:
        state: ``batch x state_dim`` next full state.
        reward: ``batch`` rewards r_t.
        terminated: ``batch`` booleans, true where the system reached a terminal state (goal
            or failure). Time limits are not terminal; the roll-out engine and
            :class:`CoreEnv` truncate at :attr:`BatchedCore.max_steps`.
    """

    state: FloatArray
    reward: FloatArray
    terminated: NDArray[np.bool_]


@dataclass(frozen=True)
class PreferenceTask:
    """A domain's chapter-6 variant (sec. 6.4.1): constructor arguments, K, horizon, target.

    Attributes:
        kwargs: constructor arguments of the core for the preference experiments.
        K: length of the trajectories shown in a query.
        horizon: steps of an evaluation episode.
        description: the expert's target behaviour, in words (its reference controller).
    """

    kwargs: dict[str, Any] = field(default_factory=dict)
    K: int = 10
    horizon: int = 1000
    description: str = ""


class BatchedCore(abc.ABC):
    """A domain's dynamics, reward and features over a batch of independent systems.

    Subclasses set :attr:`observation_space` and :attr:`action_space` (for *one* system),
    :attr:`max_steps`, :attr:`n_features` and implement :meth:`reset`, :meth:`step`,
    :meth:`observe` and :meth:`features`. Cores hold configuration only, never the state, so
    one core serves any number of concurrent roll-outs.

    Actions are passed as arrays with a leading batch axis: ``batch`` integers for a
    :class:`~gymnasium.spaces.Discrete` action space, ``batch x k`` integers for
    :class:`~gymnasium.spaces.MultiDiscrete` and ``batch x k`` floats for
    :class:`~gymnasium.spaces.Box`.
    """

    observation_space: spaces.Box
    action_space: spaces.Space[Any]
    max_steps: int
    n_features: int
    #: Names of the observation components, for plots and feature documentation.
    observation_names: ClassVar[tuple[str, ...]]
    #: The short name experiments use for the domain (``"mountain-car"``, ``"arm"``, …);
    #: empty for cores that no experiment names (wrappers take their core's).
    name: ClassVar[str] = ""
    #: ``n_actions x act_dim``: the real vector of each discrete action in the state-action
    #: kernel of ch. 6 (sec. 6.4.1); ``None`` where the domain is not a preference benchmark.
    kernel_actions: ClassVar[FloatArray | None] = None
    #: The chapter-6 variant of the domain, ``None`` where it is not a preference benchmark.
    preference_task: ClassVar[PreferenceTask | None] = None

    @abc.abstractmethod
    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        """Draw ``n`` start states from P_0; returns ``n x state_dim``."""

    @abc.abstractmethod
    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        """Advance every system one step under ``action`` (validated by the caller)."""

    @abc.abstractmethod
    def observe(self, state: FloatArray) -> FloatArray:
        """The observation of each system, ``batch x obs_dim``."""

    @abc.abstractmethod
    def features(self, obs: FloatArray) -> FloatArray:
        """The thesis's policy features φ(s): ``... x obs_dim`` → ``... x n_features``."""

    @abc.abstractmethod
    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        """Whether observations ``... x obs_dim`` lie in the terminal set (goal or failure).

        ``step`` terminates exactly where this holds for the next observation; learned
        models (MBOA, ch. 5) use it to end simulated episodes.
        """

    # -- what else a domain knows about itself; every default says what it assumes --------

    def observation_box(self) -> tuple[FloatArray, FloatArray]:
        """Bounds ``(low, high)``, each ``obs_dim``, that hold every observation of a run.

        What a tile coder (Q-learning with CMAC) covers. The default is the observation
        space, which must then be bounded; domains with unbounded components override it.
        """
        return _finite_box(self, "observation_box")

    def typical_box(self) -> tuple[FloatArray, FloatArray]:
        """The region ``(low, high)`` of observations a competent policy keeps to.

        LSPI spreads its radial basis centres over it. The default is the observation space.
        """
        return _finite_box(self, "typical_box")

    def reference_controller(self) -> Controller:
        """A hand-written controller that knows the physics: what a competent policy scores.

        A sanity floor for every learner and the demo's baseline, and the target behaviour
        of the automated expert of ch. 6.
        """
        raise ValueError(f"no reference controller for {type(self).__name__}")

    def query_starts(self, n: int, rng: np.random.Generator) -> FloatArray:
        """P̂0 of ch. 6: ``n`` start states ``n x state_dim`` of trajectory preference queries."""
        raise ValueError(f"{type(self).__name__} defines no start states for preference queries")

    def hand_model_features(self) -> Callable[[FloatArray, NDArray[Any]], FloatArray] | None:
        """Hand-constructed transition features φ(s, a) for learned linear models (eq. 5.4).

        ``None`` (the default) when the domain has none; MBOA then only has the generic set.
        """
        return None

    def info(self, state: FloatArray) -> dict[str, FloatArray]:
        """Extra per-system quantities for :class:`CoreEnv`'s ``info`` (none by default)."""
        return {}

    def validate_action(self, action: Any, n: int) -> NDArray[Any]:
        """Return ``action`` as an array for ``n`` systems, or raise ``ValueError``.

        The error names the bad value and what was expected: the shape, the dtype kind and the
        range of the action space.
        """
        space = self.action_space
        arr = np.asarray(action)
        if isinstance(space, spaces.Discrete):
            expected_shape: tuple[int, ...] = (n,)
            ok_kind = arr.dtype.kind in "iu"
        elif isinstance(space, spaces.MultiDiscrete):
            expected_shape = (n, *space.shape)
            ok_kind = arr.dtype.kind in "iu"
        elif isinstance(space, spaces.Box):
            expected_shape = (n, *space.shape)
            ok_kind = arr.dtype.kind in "iuf"
        else:  # pragma: no cover - every core uses one of the three spaces above
            raise TypeError(f"unsupported action space {space!r}")
        if arr.shape != expected_shape or not ok_kind:
            raise ValueError(
                f"action must be an array of shape {expected_shape} of {_expected(space)}, "
                f"got shape {arr.shape} and dtype {arr.dtype}"
            )
        if isinstance(space, spaces.Discrete):
            bad = (arr < space.start) | (arr >= space.start + space.n)
        elif isinstance(space, spaces.MultiDiscrete):
            bad = (arr < 0) | (arr >= space.nvec)
        else:
            bad = ~np.isfinite(arr) | (arr < space.low) | (arr > space.high)
        if bad.any():
            raise ValueError(
                f"action out of range: expected {_expected(space)}, got {arr[bad][:5].tolist()}"
            )
        return arr


class CoreWrapper(BatchedCore):
    """A core that delegates everything to ``core``; subclasses override what they change.

    The batched analogue of :class:`gymnasium.Wrapper`: spaces, features, the terminal set,
    action validation, the episode cap and the domain's own knowledge (boxes, reference
    controller, query starts, model features) are ``core``'s unless overridden.
    """

    def __init__(self, core: BatchedCore, max_steps: int | None = None) -> None:
        self.core = core
        self.observation_space = core.observation_space
        self.action_space = core.action_space
        self.n_features = core.n_features
        self.max_steps = core.max_steps if max_steps is None else max_steps
        self.observation_names = core.observation_names  # type: ignore[misc]
        self.name = core.name  # type: ignore[misc]

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        return self.core.reset(n, rng)

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        return self.core.step(state, action, rng)

    def observe(self, state: FloatArray) -> FloatArray:
        return self.core.observe(state)

    def features(self, obs: FloatArray) -> FloatArray:
        return self.core.features(obs)

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        return self.core.terminal(obs)

    def info(self, state: FloatArray) -> dict[str, FloatArray]:
        return self.core.info(state)

    def validate_action(self, action: Any, n: int) -> NDArray[Any]:
        return self.core.validate_action(action, n)

    def observation_box(self) -> tuple[FloatArray, FloatArray]:
        return self.core.observation_box()

    def typical_box(self) -> tuple[FloatArray, FloatArray]:
        return self.core.typical_box()

    def reference_controller(self) -> Controller:
        return self.core.reference_controller()

    def query_starts(self, n: int, rng: np.random.Generator) -> FloatArray:
        return self.core.query_starts(n, rng)

    def hand_model_features(self) -> Callable[[FloatArray, NDArray[Any]], FloatArray] | None:
        return self.core.hand_model_features()


def _expected(space: spaces.Space[Any]) -> str:
    """What :meth:`BatchedCore.validate_action` expects of an action, for its messages."""
    if isinstance(space, spaces.Discrete):
        return f"integers in [{int(space.start)}, {int(space.start + space.n - 1)}]"
    if isinstance(space, spaces.MultiDiscrete):
        return f"integers in [0, nvec-1] with nvec={space.nvec.tolist()}"
    assert isinstance(space, spaces.Box)
    return f"finite floats in [{space.low.tolist()}, {space.high.tolist()}]"


def _finite_box(core: BatchedCore, what: str) -> tuple[FloatArray, FloatArray]:
    low = np.asarray(core.observation_space.low, dtype=np.float64)
    high = np.asarray(core.observation_space.high, dtype=np.float64)
    with np.errstate(over="ignore"):
        finite = np.all(np.isfinite(high - low))
    if finite:
        return low, high
    raise ValueError(
        f"{type(core).__name__} has an unbounded observation space ({core.observation_space}) "
        f"and defines no {what}"
    )


class CoreEnv(gym.Env[FloatArray, Any]):
    """One system of a :class:`BatchedCore` as a Gymnasium environment.

    The wrapper keeps the state and the step counter; the core does everything else. It
    truncates at ``core.max_steps``. Randomness comes only from ``self.np_random``, so for the
    same seed the trajectory equals the batch-of-one trajectory of the core driven by
    ``numpy.random.default_rng(seed)``.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 - Gymnasium's own convention

    def __init__(self, core: BatchedCore) -> None:
        self.core = core
        self.observation_space = core.observation_space  # type: ignore[assignment]
        self.action_space = core.action_space
        self._state: FloatArray | None = None
        self._t = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self.core.reset(1, self.np_random)
        self._t = 0
        return self._observation(), self._info()

    def step(self, action: Any) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        batched = self.core.validate_action(np.asarray(action)[None], 1)
        result = self.core.step(self._state, batched, self.np_random)
        self._state = result.state
        self._t += 1
        terminated = bool(result.terminated[0])
        truncated = not terminated and self._t >= self.core.max_steps
        return self._observation(), float(result.reward[0]), terminated, truncated, self._info()

    @property
    def state(self) -> FloatArray:
        """The full internal state of the system (a copy), ``state_dim``."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state[0].copy()

    def _observation(self) -> FloatArray:
        assert self._state is not None
        return self.core.observe(self._state)[0].astype(self.observation_space.dtype)

    def _info(self) -> dict[str, Any]:
        assert self._state is not None
        return {k: v[0] for k, v in self.core.info(self._state).items()}
