"""Mountain car with two actions and the thesis's 8 polynomial policy features (ch. 5, 6)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bayesrl.envs.core import (
    Controller,
    CoreEnv,
    PreferenceTask,
    ScalarCore,
    StepResult,
    env_metadata,
)
from bayesrl.envs.rendering import Canvas
from bayesrl.utils import FloatArray, check_choice, check_positive_int

MIN_POSITION = -1.2
MAX_POSITION = 0.6
MAX_SPEED = 0.07
FORCE = 0.001
GRAVITY = 0.0025
#: The valley floor, where sin(3x) (the hill's height) is lowest: x = −π/6.
VALLEY_BOTTOM = -math.pi / 6
START_MODES = ("uniform", "fixed")
POSITION_CENTRE = (MIN_POSITION + MAX_POSITION) / 2
POSITION_HALF_RANGE = (MAX_POSITION - MIN_POSITION) / 2


def mountain_car_features(obs: FloatArray, speed_scale: float = MAX_SPEED) -> FloatArray:
    """φ(s) = (x, v, x², x³, xv, x²v, x³v, v²) of thesis sec. 5.3.2 / 6.4.1, on scaled x, v.

    Position is first mapped to [−1, 1] by its range, x ← (x + 0.3) / 0.9, and velocity
    divided by ``speed_scale``: by default the speed cap 0.07, so v ← v / 0.07 lies in
    [−1, 1] too (our choice; the thesis does not say). On the raw state, v ≤ 0.07 makes
    every policy in the thesis's search box [−1, 1]^16 nearly uniformly random, and random
    policies almost never reach the goal. With the cap as the scale, the box still holds no
    policy that reaches the goal within 200 steps from the valley floor; a swing's speed,
    0.01, makes the box's energy-pumping policy do so (fig. 5.4's setting;
    docs/decisions.md, "Policy features are scaled to the search box").

    Args:
        obs: ``... x 2`` observations (position x, velocity v).
        speed_scale: the speed that maps to 1.

    Returns:
        ``... x 8`` features; with 2 actions the softmax policy has 16 parameters.
    """
    x = (obs[..., 0] - POSITION_CENTRE) / POSITION_HALF_RANGE
    v = obs[..., 1] / speed_scale
    return np.stack([x, v, x**2, x**3, x * v, x**2 * v, x**3 * v, v**2], axis=-1)


def energy_pumping(obs: FloatArray, rng: np.random.Generator | None = None) -> NDArray[np.int64]:
    """The reference controller: push in the direction of motion (push right at rest).

    It pumps energy every swing.
    """
    return (obs[:, 1] >= 0.0).astype(np.int64)


@dataclass(frozen=True)
class MountainCarTransitionFeatures:
    """Hand-constructed mountain-car features φ(s, a) = [1, x, v, 1[a = 1], cos 3x] (sec. 5.3.2).

    With push = 2a − 1, the true update v′ = v + 0.001·push − 0.0025·cos 3x, x′ = x + v′ is
    linear in these five features away from the velocity and position clipping, so a least-
    squares fit recovers it exactly from a few episodes. The model's clipping to the
    observation box reproduces the speed limit and the left wall's position, but not the
    wall's velocity reset (v ← 0), so simulated episodes that hit the wall linger there.
    """

    def __call__(self, obs: FloatArray, actions: NDArray[Any]) -> FloatArray:
        s = np.asarray(obs, dtype=np.float64)
        x, v = s[..., 0], s[..., 1]
        push_right = (np.asarray(actions) == 1).astype(np.float64)
        return np.stack([np.ones_like(x), x, v, push_right, np.cos(3.0 * x)], axis=-1)


class MountainCarCore(ScalarCore):
    """Batched mountain-car dynamics (Gymnasium's ``MountainCar-v0`` with actions ±1).

    State = observation = (x, v). See :class:`MountainCarEnv` for the full specification.
    """

    observation_names: ClassVar[tuple[str, ...]] = ("x", "v")

    name: ClassVar[str] = "mountain-car"
    kernel_actions: ClassVar[FloatArray] = np.array([[-1.0], [1.0]])
    preference_task: ClassVar[PreferenceTask] = PreferenceTask(
        {}, K=10, horizon=400, description="push in the direction of motion (energy pumping)"
    )

    def __init__(
        self,
        max_steps: int = 400,
        goal_position: float = 0.5,
        start: str = "uniform",
        speed_scale: float = MAX_SPEED,
    ) -> None:
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.start = check_choice("start", start, START_MODES)
        if not (isinstance(speed_scale, int | float) and 0.0 < speed_scale <= MAX_SPEED):
            raise ValueError(
                f"speed_scale must lie in (0, {MAX_SPEED}] (the speed that maps to 1 in the "
                f"policy features), got {speed_scale!r}"
            )
        self.speed_scale = float(speed_scale)
        if not MIN_POSITION < goal_position <= MAX_POSITION:
            raise ValueError(
                f"goal_position must lie in ({MIN_POSITION}, {MAX_POSITION}], got {goal_position!r}"
            )
        self.goal_position = float(goal_position)
        self.observation_space = spaces.Box(
            low=np.array([MIN_POSITION, -MAX_SPEED]),
            high=np.array([MAX_POSITION, MAX_SPEED]),
            dtype=np.float64,
        )
        self.action_space = spaces.Discrete(2)
        self.n_features = 8

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        """x ~ U[−0.6, −0.4] (Gymnasium's, ``start="uniform"``) or x = −π/6, the valley floor
        (``start="fixed"``: sec. 5.3.2, "from a fixed position at the base of a hill"); v = 0.
        The fixed start draws nothing from ``rng``."""
        n = check_positive_int("n", n)
        if self.start == "fixed":
            return np.stack([np.full(n, VALLEY_BOTTOM), np.zeros(n)], axis=-1)
        return np.stack([rng.uniform(-0.6, -0.4, size=n), np.zeros(n)], axis=-1)

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        x, v = state[:, 0], state[:, 1]
        push = 2.0 * action - 1.0  # 0 -> -1 (left), 1 -> +1 (right)
        v = np.clip(v + push * FORCE - GRAVITY * np.cos(3.0 * x), -MAX_SPEED, MAX_SPEED)
        x = np.clip(x + v, MIN_POSITION, MAX_POSITION)
        v = np.where((x == MIN_POSITION) & (v < 0.0), 0.0, v)
        next_state = np.stack([x, v], axis=-1)
        return StepResult(next_state, np.full(x.shape, -1.0), self.terminal(next_state))

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        return np.asarray(obs[..., 0] >= self.goal_position)

    def observe(self, state: FloatArray) -> FloatArray:
        return state

    def features(self, obs: FloatArray) -> FloatArray:
        return mountain_car_features(obs, self.speed_scale)

    # -- one system in Python floats: the same operations in the same order as ``step`` ----

    render_fps: ClassVar[int] = 30  # Gymnasium's

    def reset_one(self, rng: np.random.Generator) -> tuple[float, float]:
        x, v = self.reset(1, rng)[0].tolist()
        return x, v

    def step_one(
        self, state: tuple[float, float], action: Any, rng: np.random.Generator
    ) -> tuple[tuple[float, float], float, bool]:
        x, v = state
        push = 2.0 * action - 1.0
        v = min(max(v + push * FORCE - GRAVITY * math.cos(3.0 * x), -MAX_SPEED), MAX_SPEED)
        x = min(max(x + v, MIN_POSITION), MAX_POSITION)
        if x == MIN_POSITION and v < 0.0:
            v = 0.0
        return (x, v), -1.0, x >= self.goal_position

    def frame(self, state: FloatArray, path: FloatArray | None = None) -> NDArray[np.uint8]:
        """The valley y = 0.45·sin(3x) + 0.55, the car (black, grey wheels) tilted with the
        slope, and the goal flag (yellow) at ``goal_position``, as Gymnasium draws them."""
        scale = 600 / (MAX_POSITION - MIN_POSITION)
        canvas = Canvas(600, 400, scale, origin=(MIN_POSITION, 0.0), anchor=(0.0, 400.0))

        def height(x: float) -> float:
            return 0.45 * math.sin(3 * x) + 0.55

        hill = [(x, height(x)) for x in np.linspace(MIN_POSITION, MAX_POSITION, 100)]
        canvas.polygon([(MIN_POSITION, 0.0), *hill, (MAX_POSITION, 0.0)], (200, 225, 180))
        canvas.polyline(hill, (0, 0, 0), 2)
        flag_x, flag_y = self.goal_position, height(self.goal_position)
        canvas.line((flag_x, flag_y), (flag_x, flag_y + 0.1), (0, 0, 0), 2)
        canvas.polygon(
            [(flag_x, flag_y + 0.1), (flag_x, flag_y + 0.075), (flag_x + 0.05, flag_y + 0.0875)],
            (204, 204, 0),
        )
        x = float(state[0])
        angle = math.atan(1.35 * math.cos(3 * x))  # the slope dy/dx of the valley
        c, s = math.cos(angle), math.sin(angle)
        clearance = 10 / scale
        base = np.array([x, height(x)]) + clearance * np.array([-s, c])

        def body(u: float, w: float) -> tuple[float, float]:
            return float(base[0] + c * u - s * w), float(base[1] + s * u + c * w)

        half, tall = 20 / scale, 20 / scale
        canvas.polygon(
            [body(-half, 0), body(-half, tall), body(half, tall), body(half, 0)], (0, 0, 0)
        )
        for u in (-half * 0.6, half * 0.6):
            canvas.circle(body(u, 0.0), 5, (128, 128, 128))
        return canvas.to_array()

    def observation_box(self) -> tuple[FloatArray, FloatArray]:
        """The state bounds: x ∈ [−1.2, 0.6], v ∈ [−0.07, 0.07]."""
        return np.array([MIN_POSITION, -MAX_SPEED]), np.array([MAX_POSITION, MAX_SPEED])

    def reference_controller(self) -> Controller:
        """:func:`energy_pumping`."""
        return energy_pumping

    def query_starts(self, n: int, rng: np.random.Generator) -> FloatArray:
        """P̂0 for mountain car: uniform on the state box, x ∈ [−1.2, 0.5), v ∈ [−0.07, 0.07]."""
        return np.stack([rng.uniform(-1.2, 0.5, n), rng.uniform(-0.07, 0.07, n)], axis=-1)

    def hand_model_features(self) -> MountainCarTransitionFeatures:
        """:class:`MountainCarTransitionFeatures` (sec. 5.3.2)."""
        return MountainCarTransitionFeatures()


class MountainCarEnv(CoreEnv):
    """
    ## Description

    An under-powered car in a valley must rock back and forth to reach the top of the right
    hill (Moore 1990; thesis sec. 5.3.2 and 6.4.1). The dynamics are Gymnasium's
    ``MountainCar-v0``; the thesis's car has two actions and an episode cap of 400 steps.

    ## Action Space

    ``Discrete(2)``: 0 pushes left (a = −1), 1 pushes right (a = +1).

    ## Observation Space

    ``Box([-1.2, -0.07], [0.6, 0.07], float64)``: position x and velocity v.

    ## Transition

    v ← clip(v + 0.001·a − 0.0025·cos(3x), ±0.07), x ← clip(x + v, [−1.2, 0.6]); v ← 0 when
    the car hits the left wall moving left.

    ## Rewards

    −1 per step (the thesis's cost of time).

    ## Starting State

    x ~ U[−0.6, −0.4], v = 0 (``start="uniform"``); or x = −π/6, v = 0 (``start="fixed"``).

    ## Episode End

    Terminated when x ≥ ``goal_position``; truncated after ``max_steps`` steps.

    ## Arguments

    - ``max_steps`` (int, default 400): episode cap (thesis sec. 5.3.2).
    - ``goal_position`` (float, default 0.5): the goal line.
    - ``start`` (``"uniform"``, the default, or ``"fixed"``): x₀ ~ U[−0.6, −0.4] as in
      Gymnasium, or x₀ = −π/6, the valley floor (the thesis's fixed start, sec. 5.3.2); v₀ = 0.
    - ``speed_scale`` (float in (0, 0.07], default 0.07): the speed that maps to 1 in the
      policy features (fig. 5.4 uses 0.01).
    - ``render_mode`` (``None``, ``"rgb_array"`` or ``"human"``).

    The policy features φ(s) are :func:`mountain_car_features`.
    """

    metadata = env_metadata(MountainCarCore)

    def __init__(
        self,
        max_steps: int = 400,
        goal_position: float = 0.5,
        start: str = "uniform",
        speed_scale: float = MAX_SPEED,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(
            MountainCarCore(
                max_steps=max_steps,
                goal_position=goal_position,
                start=start,
                speed_scale=speed_scale,
            ),
            render_mode,
        )
