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
        description: the expert's target behaviour, in words.
        target_theta: the expert's target as parameters θ* of the learner's softmax policy,
            from the core; None: the core's reference controller is the target.
    """

    kwargs: dict[str, Any] = field(default_factory=dict)
    K: int = 10
    horizon: int = 1000
    description: str = ""
    target_theta: Callable[[Any], FloatArray] | None = None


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

    # -- one system: the path CoreEnv steps. Cores with scalar dynamics override all five;
    # the defaults run a batch of one and hold the state as a ``1 x state_dim`` array. -----

    def reset_one(self, rng: np.random.Generator) -> Any:
        """One start state in the core's single-system form (drawn as ``reset(1, rng)``)."""
        return self.reset(1, rng)

    def step_one(
        self, state: Any, action: Any, rng: np.random.Generator
    ) -> tuple[Any, float, bool]:
        """``(next state, reward, terminated)`` of one system under one validated action.

        The action is an ``int`` for a :class:`~gymnasium.spaces.Discrete` space and an array
        of the action space's shape otherwise. An override must give exactly the numbers of
        :meth:`step` on a batch of one, drawing the same random numbers.
        """
        result = self.step(state, np.asarray(action)[None], rng)
        return result.state, float(result.reward[0]), bool(result.terminated[0])

    def observe_one(self, state: Any) -> FloatArray:
        """The observation ``obs_dim`` of one system's state."""
        return np.array(self.observe(state)[0], dtype=self.observation_space.dtype)

    def info_one(self, state: Any) -> dict[str, Any]:
        """:meth:`info` of one system's state."""
        return {k: v[0] for k, v in self.info(state).items()}

    def state_row(self, state: Any) -> FloatArray:
        """One system's state as a fresh ``state_dim`` array (the batched layout)."""
        return np.array(state[0], dtype=np.float64)

    def from_row(self, row: FloatArray) -> Any:
        """The single-system form of a ``state_dim`` state: the inverse of :meth:`state_row`."""
        return np.array(row, dtype=np.float64).reshape(1, -1)

    # -- rendering ------------------------------------------------------------------------

    #: Frames per second of the domain's animations (its time step, where it has one).
    render_fps: ClassVar[int] = 30

    def frame(self, state: FloatArray, path: FloatArray | None = None) -> NDArray[np.uint8]:
        """A picture of one system: ``height x width x 3`` uint8 RGB.

        Args:
            state: one state, ``state_dim``.
            path: the states of the episode so far, ``t x state_dim`` (the last is ``state``),
                for domains that draw the way travelled (the maze, the bicycle's track).
        """
        raise NotImplementedError(f"{type(self).__name__} does not render")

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


class ScalarCore(BatchedCore):
    """A core whose single-system form is a tuple of Python floats (``state_dim`` of them).

    Subclasses write :meth:`reset_one` and :meth:`step_one` in scalar arithmetic; the state
    conversions here are the tuple's, and the observation and ``info`` default to the
    state itself and nothing (override where they differ).
    """

    def observe_one(self, state: Any) -> FloatArray:
        return np.array(state)

    def info_one(self, state: Any) -> dict[str, Any]:
        return {}

    def state_row(self, state: Any) -> FloatArray:
        return np.array(state)

    def from_row(self, row: FloatArray) -> Any:
        return tuple(np.asarray(row, dtype=np.float64).tolist())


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
        self.render_fps = core.render_fps  # type: ignore[misc]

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

    def frame(self, state: FloatArray, path: FloatArray | None = None) -> NDArray[np.uint8]:
        return self.core.frame(state, path)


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


def _single_action_validator(space: spaces.Space[Any]) -> Callable[[Any], Any]:
    """A fast check of one action for :class:`CoreEnv`, in the user's shapes.

    Returns ``validate(action)``: an ``int`` for a Discrete space, a float64 array of the
    space's shape for a Box (a scalar is accepted for shape ``(1,)``, as Gymnasium's own
    one-dimensional continuous envs do), an int64 array for a MultiDiscrete space. Bad
    actions raise ``ValueError`` naming the value and what was expected.
    """
    if isinstance(space, spaces.Discrete):
        low, high = int(space.start), int(space.start + space.n)
        expected = f"an integer in [{low}, {high - 1}]"

        def discrete(action: Any) -> int:
            # Python and numpy integers pass in two comparisons; the rest takes the long way.
            if type(action) is int or (isinstance(action, np.integer)):
                a = int(action)
                if low <= a < high:
                    return a
                raise ValueError(f"action out of range: expected {expected}, got {a}")
            arr = np.asarray(action)
            if arr.shape != () or arr.dtype.kind not in "iu":
                raise ValueError(
                    f"action must be {expected} (integers of {space}), got {action!r} "
                    f"of shape {arr.shape} and dtype {arr.dtype}"
                )
            return discrete(int(arr))

        return discrete

    if isinstance(space, spaces.Box):
        shape = space.shape
        low_b, high_b = space.low.astype(np.float64), space.high.astype(np.float64)
        scalar_ok = shape == (1,)
        lo, hi = (float(low_b[0]), float(high_b[0])) if scalar_ok else (0.0, 0.0)
        accepted = (
            "a scalar or an array of shape (1,)" if scalar_ok else f"an array of shape {shape}"
        )
        expected_box = f"finite floats in [{low_b.tolist()}, {high_b.tolist()}]"

        def box(action: Any) -> FloatArray:
            if scalar_ok and (type(action) is float or type(action) is int):
                v = float(action)
                if lo <= v <= hi:  # false for NaN
                    return np.array((v,))
                raise ValueError(f"action out of range: expected {expected_box}, got {[v]}")
            if type(action) is np.ndarray and action.dtype == np.float64 and action.shape == shape:
                arr = action  # what a policy returns: no conversion
            else:
                arr = np.asarray(action)
                if arr.dtype.kind not in "iuf" or not (
                    arr.shape == shape or (scalar_ok and arr.shape == ())
                ):
                    raise ValueError(
                        f"action must be {accepted} of {expected_box}, got shape {arr.shape} "
                        f"and dtype {arr.dtype}"
                    )
                arr = arr.astype(np.float64, copy=False).reshape(shape)
            if scalar_ok:
                v = float(arr[0])
                ok = lo <= v <= hi  # false for NaN
            else:
                ok = bool(np.all((arr >= low_b) & (arr <= high_b)))
            if not ok:
                raise ValueError(
                    f"action out of range: expected {expected_box}, got {arr.tolist()}"
                )
            return arr

        return box

    if isinstance(space, spaces.MultiDiscrete):
        nvec = space.nvec

        def multi(action: Any) -> NDArray[np.int64]:
            arr = np.asarray(action)
            if arr.shape != nvec.shape or arr.dtype.kind not in "iu":
                raise ValueError(
                    f"action must be an array of shape {nvec.shape} of integers in [0, nvec-1] "
                    f"with nvec={nvec.tolist()}, got shape {arr.shape} and dtype {arr.dtype}"
                )
            if np.any((arr < 0) | (arr >= nvec)):
                raise ValueError(
                    f"action out of range: expected integers in [0, nvec-1] with "
                    f"nvec={nvec.tolist()}, got {arr.tolist()}"
                )
            return arr.astype(np.int64, copy=False)

        return multi

    raise TypeError(f"unsupported action space {space!r}")  # pragma: no cover


class _Path:
    """The states of the running episode, for frames that draw the way travelled.

    Appends in amortised constant time into a doubling array, so rendering every step of a
    long episode (the bicycle's 30,000) stays linear in its length.
    """

    def __init__(self, first: FloatArray) -> None:
        self._rows = np.empty((64, len(first)))
        self._rows[0] = first
        self._n = 1

    def append(self, row: FloatArray) -> None:
        if self._n == len(self._rows):
            self._rows = np.concatenate([self._rows, np.empty_like(self._rows)])
        self._rows[self._n] = row
        self._n += 1

    def frame(self, core: BatchedCore) -> NDArray[np.uint8]:
        """``core.frame`` of the last state, with the path so far."""
        path = self._rows[: self._n]
        return core.frame(path[-1], path)


#: The render modes of every environment: "human" opens a pygame window (where a display
#: exists), "rgb_array" returns the frame.
RENDER_MODES = ["human", "rgb_array"]


def env_metadata(core_cls: type[BatchedCore]) -> dict[str, Any]:
    """Gymnasium ``metadata`` of an environment over ``core_cls``: render modes and fps."""
    return {"render_modes": RENDER_MODES, "render_fps": core_cls.render_fps}


class CoreEnv(gym.Env[FloatArray, Any]):
    """One system of a :class:`BatchedCore` as a Gymnasium environment.

    The wrapper keeps the state and the step counter; the core does everything else. It
    truncates at ``core.max_steps``. Randomness comes only from ``self.np_random``, so for the
    same seed the trajectory equals the batch-of-one trajectory of the core driven by
    ``numpy.random.default_rng(seed)``.

    ``step`` runs the core's single-system path (:meth:`BatchedCore.step_one`: scalar Python
    arithmetic where the domain provides it, the same numbers as the batched step) behind one
    action check. Stepping on after ``terminated`` warns once per episode, as Gymnasium's
    classic-control environments do; past ``truncated`` the dynamics stay defined and, as
    with Gymnasium's ``TimeLimit``, stepping on is silent (the PPO baseline trains past the
    core's cap). ``render_mode="rgb_array"`` returns the domain's frame
    (:meth:`BatchedCore.frame`), ``"human"`` shows it in a pygame window on every step.
    """

    metadata = {"render_modes": RENDER_MODES, "render_fps": 30}  # noqa: RUF012 - Gymnasium's own

    def __init__(self, core: BatchedCore, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}"
            )
        self.core = core
        self.observation_space = core.observation_space  # type: ignore[assignment]
        self.action_space = core.action_space
        self.metadata = {**type(self).metadata, "render_fps": core.render_fps}
        self.render_mode = render_mode
        self._state: Any = None
        self._t = 0
        self._ended = False
        self._warned = False
        self._path: _Path | None = None
        self._window: Any = None
        # Bound once: the hot path pays no attribute look-ups on the core.
        self._validate = _single_action_validator(core.action_space)
        self._step_one = core.step_one
        self._observe_one = core.observe_one
        self._info_one = core.info_one
        self._max_steps = core.max_steps

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self.core.reset_one(self.np_random)
        self._t = 0
        self._ended = self._warned = False
        if self.render_mode is not None:
            self._path = _Path(self.core.state_row(self._state))
            if self.render_mode == "human":
                self.render()
        return self._observe_one(self._state), self._info_one(self._state)

    def step(self, action: Any) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        state = self._state
        if state is None:
            raise RuntimeError("call reset() before step()")
        if self._ended and not self._warned:
            self._warned = True
            gym.logger.warn(
                "You are calling 'step()' even though this environment has already returned "
                "terminated = True. You should always call 'reset()' once you receive "
                "'terminated = True' -- any further steps are undefined behavior."
            )
        state, reward, terminated = self._step_one(state, self._validate(action), self.np_random)
        self._state = state
        self._t += 1
        truncated = not terminated and self._t >= self._max_steps
        if terminated:
            self._ended = True
        if self._path is not None:
            self._path.append(self.core.state_row(state))
            if self.render_mode == "human":
                self.render()
        return self._observe_one(state), reward, terminated, truncated, self._info_one(state)

    def render(self) -> NDArray[np.uint8] | None:
        """The current frame (``"rgb_array"``), or show it in a window (``"human"``)."""
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode, e.g. "
                'gym.make("bayesrl/...", render_mode="rgb_array")'
            )
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        frame = self._frame()
        if self.render_mode == "rgb_array":
            return frame
        from bayesrl.envs.rendering import Window

        if self._window is None:
            self._window = Window(frame.shape[1], frame.shape[0], self.metadata["render_fps"])
        self._window.show(frame)
        return None

    def _frame(self) -> NDArray[np.uint8]:
        assert self._path is not None
        return self._path.frame(self.core)

    def close(self) -> None:
        if self._window is not None:
            self._window.close()
            self._window = None

    @property
    def state(self) -> FloatArray:
        """The full internal state of the system (a copy), ``state_dim``."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self.core.state_row(self._state)

    @state.setter
    def state(self, row: FloatArray) -> None:
        """Put the system in state ``row`` (``state_dim``), as one may with Gymnasium's envs."""
        if self._state is None:
            raise RuntimeError("call reset() before setting the state")
        arr = np.asarray(row, dtype=np.float64)
        expected = self.core.state_row(self._state).shape
        if arr.shape != expected:
            raise ValueError(f"state must have shape {expected}, got {arr.shape}")
        self._state = self.core.from_row(arr)
        if self.render_mode is not None:
            self._path = _Path(self.core.state_row(self._state))


class CoreVectorEnv(gym.vector.VectorEnv[FloatArray, NDArray[Any], NDArray[Any]]):
    """``num_envs`` systems of a :class:`BatchedCore` as a native Gymnasium ``VectorEnv``.

    One batched core step per ``step`` (no sub-processes, no per-env Python loop); what
    ``gymnasium.make_vec("bayesrl/<Name>-v0", num_envs=N)`` returns. Autoreset is Gymnasium
    1.x's ``NEXT_STEP`` mode: the step after a sub-environment terminates or truncates resets
    it, returns its first observation with reward 0 and both flags false, and ignores its
    action. Randomness comes only from ``self.np_random``: a seeded reset draws the start
    states as ``core.reset(N, numpy.random.default_rng(seed))``, each step advances every
    system with ``core.step`` and then redraws the start states of the systems due for reset
    with ``core.reset(k, rng)``, in row order.

    ``info`` holds the core's per-system quantities (:meth:`BatchedCore.info`), each with its
    ``"_name"`` mask, as Gymnasium's vector envs do. ``render_mode="rgb_array"`` renders a
    tuple of one frame per sub-environment.

    Args:
        core: the domain.
        num_envs: N, the number of systems.
        render_mode: ``None`` or ``"rgb_array"``.
    """

    metadata = {  # noqa: RUF012 - Gymnasium's own convention
        "render_modes": ["rgb_array"],
        "render_fps": 30,
        "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self, core: BatchedCore, num_envs: int = 1, render_mode: str | None = None
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.core = core
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": core.render_fps}
        self.single_observation_space = core.observation_space
        self.single_action_space = core.action_space
        self.observation_space = gym.vector.utils.batch_space(core.observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(core.action_space, self.num_envs)
        self._state: FloatArray | None = None
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._paths: list[_Path] = []

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self.core.reset(self.num_envs, self.np_random)
        self._t[:] = 0
        self._autoreset[:] = False
        if self.render_mode is not None:
            self._paths = [_Path(row) for row in self._state]
        return self._observation(), self._info()

    def step(
        self, actions: Any
    ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        result = self.core.step(
            self._state, self.core.validate_action(actions, self.num_envs), self.np_random
        )
        state, reward, terminated = result.state, result.reward, result.terminated
        self._t += 1
        restart = self._autoreset
        if restart.any():
            state[restart] = self.core.reset(int(restart.sum()), self.np_random)
            self._t[restart] = 0
            reward = np.where(restart, 0.0, reward)
            terminated = terminated & ~restart
        truncated = (self._t >= self.core.max_steps) & ~terminated  # reset rows have t = 0
        self._state = state
        self._autoreset = terminated | truncated
        if self.render_mode is not None:
            for i, row in enumerate(state):
                if restart[i]:
                    self._paths[i] = _Path(row)
                else:
                    self._paths[i].append(row)
        return self._observation(), reward, terminated, truncated, self._info()

    def render(self) -> tuple[NDArray[np.uint8], ...] | None:
        """One frame per sub-environment (``"rgb_array"``)."""
        if self.render_mode is None:
            gym.logger.warn("You are calling render method without specifying any render mode.")
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        return tuple(path.frame(self.core) for path in self._paths)

    def _observation(self) -> FloatArray:
        assert self._state is not None
        # A copy: some cores observe their state array itself.
        return self.core.observe(self._state).astype(self.single_observation_space.dtype)

    def _info(self) -> dict[str, Any]:
        assert self._state is not None
        info: dict[str, Any] = {}
        for key, value in self.core.info(self._state).items():
            info[key] = value
            info[f"_{key}"] = np.ones(self.num_envs, dtype=bool)
        return info
