"""Acrobot swing-up (ch. 5) and handstand (ch. 6), Sutton & Barto's dynamics, batched."""

from __future__ import annotations

import math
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
from bayesrl.utils import FloatArray, check_choice, check_positive, check_positive_int

DT = 0.2
LINK_LENGTH_1 = 1.0
LINK_MASS_1 = 1.0
LINK_MASS_2 = 1.0
LINK_COM_POS_1 = 0.5
LINK_COM_POS_2 = 0.5
LINK_MOI = 1.0
GRAVITY = 9.8
MAX_VEL_1 = 4 * np.pi
MAX_VEL_2 = 9 * np.pi
TORQUES = np.array([-1.0, 0.0, 1.0])
_TORQUES_ONE = (-1.0, 0.0, 1.0)
REWARD_MODES = ("swing-up", "handstand")


def acrobot_features(obs: FloatArray) -> FloatArray:
    """φ(s) = (θ1, θ2, θ̇1, θ̇2), the raw state (thesis sec. 5.3.3 and 6.4.1).

    With 3 actions the softmax policy has 12 parameters.
    """
    return np.asarray(obs, dtype=np.float64).copy()


def foot_position(obs: FloatArray) -> FloatArray:
    """Cartesian foot position ``... x 2`` (horizontal, height) relative to the pivot.

    Height is −cos θ1 − cos(θ1 + θ2): 2 in a handstand, −2 hanging down.
    """
    t1, t2 = obs[..., 0], obs[..., 1]
    return np.stack([np.sin(t1) + np.sin(t1 + t2), -np.cos(t1) - np.cos(t1 + t2)], axis=-1)


def _derivatives(s: FloatArray, torque: FloatArray) -> FloatArray:
    """Time derivative of (θ1, θ2, θ̇1, θ̇2) — Sutton & Barto (1998) "book" equations.

    Written term for term as Gymnasium's ``AcrobotEnv._dsdt`` so the two agree to
    rounding error.
    """
    m1, m2, l1 = LINK_MASS_1, LINK_MASS_2, LINK_LENGTH_1
    lc1, lc2, i1, i2, g = LINK_COM_POS_1, LINK_COM_POS_2, LINK_MOI, LINK_MOI, GRAVITY
    theta1, theta2, dtheta1, dtheta2 = s[:, 0], s[:, 1], s[:, 2], s[:, 3]
    d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * np.cos(theta2)) + i1 + i2
    d2 = m2 * (lc2**2 + l1 * lc2 * np.cos(theta2)) + i2
    phi2 = m2 * lc2 * g * np.cos(theta1 + theta2 - np.pi / 2.0)
    phi1 = (
        -m2 * l1 * lc2 * dtheta2**2 * np.sin(theta2)
        - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * np.sin(theta2)
        + (m1 * lc1 + m2 * l1) * g * np.cos(theta1 - np.pi / 2)
        + phi2
    )
    ddtheta2 = (torque + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1**2 * np.sin(theta2) - phi2) / (
        m2 * lc2**2 + i2 - d2**2 / d1
    )
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return np.stack([dtheta1, dtheta2, ddtheta1, ddtheta2], axis=-1)


def _derivatives_one(
    s: tuple[float, float, float, float], torque: float
) -> tuple[float, float, float, float]:
    """:func:`_derivatives` of one state in Python floats, the same operations in order."""
    m1, m2, l1 = LINK_MASS_1, LINK_MASS_2, LINK_LENGTH_1
    lc1, lc2, i1, i2, g = LINK_COM_POS_1, LINK_COM_POS_2, LINK_MOI, LINK_MOI, GRAVITY
    theta1, theta2, dtheta1, dtheta2 = s
    cos2, sin2 = math.cos(theta2), math.sin(theta2)
    d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * cos2) + i1 + i2
    d2 = m2 * (lc2**2 + l1 * lc2 * cos2) + i2
    phi2 = m2 * lc2 * g * math.cos(theta1 + theta2 - math.pi / 2.0)
    phi1 = (
        -m2 * l1 * lc2 * (dtheta2 * dtheta2) * sin2
        - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * sin2
        + (m1 * lc1 + m2 * l1) * g * math.cos(theta1 - math.pi / 2)
        + phi2
    )
    ddtheta2 = (torque + d2 / d1 * phi1 - m2 * l1 * lc2 * (dtheta1 * dtheta1) * sin2 - phi2) / (
        m2 * lc2**2 + i2 - d2 * d2 / d1
    )
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return dtheta1, dtheta2, ddtheta1, ddtheta2


def _wrap_one(x: float, low: float, high: float) -> float:
    """:func:`_wrap` of one angle."""
    diff = high - low
    while x > high:
        x = x - diff
    while x < low:
        x = x + diff
    return x


def _wrap(x: FloatArray, low: float, high: float) -> FloatArray:
    """Wrap angles into [low, high] by whole turns, exactly as Gymnasium's ``wrap``."""
    diff = high - low
    x = x.copy()
    while np.any(x > high):
        x = np.where(x > high, x - diff, x)
    while np.any(x < low):
        x = np.where(x < low, x + diff, x)
    return x


def energy_pumping(obs: FloatArray, rng: np.random.Generator | None = None) -> NDArray[np.int64]:
    """The reference controller: hip torque against the upper link's angular velocity.

    The reaction torque on the upper link then acts with its swing and pumps energy until
    the foot clears the line (docs/decisions.md has its return).
    """
    return (1 - np.sign(obs[:, 2])).astype(np.int64)


class AcrobotCore(ScalarCore):
    """Batched acrobot: one RK4 step of length 0.2 per action, as Gymnasium's ``Acrobot-v1``.

    State = observation = (θ1, θ2, θ̇1, θ̇2). See :class:`AcrobotEnv`.
    """

    observation_names: ClassVar[tuple[str, ...]] = ("theta1", "theta2", "dtheta1", "dtheta2")

    name: ClassVar[str] = "acrobot"
    kernel_actions: ClassVar[FloatArray] = np.array([[-1.0], [0.0], [1.0]])
    preference_task: ClassVar[PreferenceTask] = PreferenceTask(
        {"reward_mode": "handstand", "max_steps": 500},
        K=10,
        horizon=500,
        description=(
            "hip torque against the upper link's velocity (energy pumping towards the handstand)"
        ),
    )

    def __init__(
        self,
        reward_mode: str = "swing-up",
        max_steps: int = 500,
        distance_penalty: float = 1.0,
    ) -> None:
        self.reward_mode = check_choice("reward_mode", reward_mode, REWARD_MODES)
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.distance_penalty = check_positive("distance_penalty", distance_penalty)
        high = np.array([np.pi, np.pi, MAX_VEL_1, MAX_VEL_2])
        self.observation_space = spaces.Box(low=-high, high=high, dtype=np.float64)
        self.action_space = spaces.Discrete(3)
        self.n_features = 4

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        n = check_positive_int("n", n)
        return rng.uniform(-0.1, 0.1, size=(n, 4))

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        torque = TORQUES[action]
        dt, dt2 = DT, DT / 2.0
        k1 = _derivatives(state, torque)
        k2 = _derivatives(state + dt2 * k1, torque)
        k3 = _derivatives(state + dt2 * k2, torque)
        k4 = _derivatives(state + dt * k3, torque)
        ns = state + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        ns[:, 0] = _wrap(ns[:, 0], -np.pi, np.pi)
        ns[:, 1] = _wrap(ns[:, 1], -np.pi, np.pi)
        ns[:, 2] = np.minimum(np.maximum(ns[:, 2], -MAX_VEL_1), MAX_VEL_1)
        ns[:, 3] = np.minimum(np.maximum(ns[:, 3], -MAX_VEL_2), MAX_VEL_2)
        if self.reward_mode == "swing-up":
            reward = np.full(len(ns), -1.0)
        else:
            target = np.array([0.0, 2.0])
            reward = -self.distance_penalty * np.linalg.norm(foot_position(ns) - target, axis=-1)
        return StepResult(ns, reward, self.terminal(ns))

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        if self.reward_mode == "handstand":
            return np.zeros(obs.shape[:-1], dtype=bool)
        return np.asarray(foot_position(obs)[..., 1] > 1.0)

    def observe(self, state: FloatArray) -> FloatArray:
        return state

    def features(self, obs: FloatArray) -> FloatArray:
        return acrobot_features(obs)

    # -- one system in Python floats: the same operations in the same order as ``step`` ----

    render_fps: ClassVar[int] = 15  # Gymnasium's

    def reset_one(self, rng: np.random.Generator) -> tuple[float, ...]:
        return tuple(self.reset(1, rng)[0].tolist())

    def step_one(
        self, state: tuple[float, ...], action: Any, rng: np.random.Generator
    ) -> tuple[tuple[float, ...], float, bool]:
        torque = _TORQUES_ONE[action]
        dt, dt2 = DT, DT / 2.0
        s0, s1, s2, s3 = state
        k1 = _derivatives_one((s0, s1, s2, s3), torque)
        k2 = _derivatives_one(
            (s0 + dt2 * k1[0], s1 + dt2 * k1[1], s2 + dt2 * k1[2], s3 + dt2 * k1[3]), torque
        )
        k3 = _derivatives_one(
            (s0 + dt2 * k2[0], s1 + dt2 * k2[1], s2 + dt2 * k2[2], s3 + dt2 * k2[3]), torque
        )
        k4 = _derivatives_one(
            (s0 + dt * k3[0], s1 + dt * k3[1], s2 + dt * k3[2], s3 + dt * k3[3]), torque
        )
        c = dt / 6.0
        t1 = s0 + c * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        t2 = s1 + c * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        w1 = s2 + c * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        w2 = s3 + c * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
        t1 = _wrap_one(t1, -math.pi, math.pi)
        t2 = _wrap_one(t2, -math.pi, math.pi)
        w1 = min(max(w1, -MAX_VEL_1), MAX_VEL_1)
        w2 = min(max(w2, -MAX_VEL_2), MAX_VEL_2)
        height = -math.cos(t1) - math.cos(t1 + t2)
        if self.reward_mode == "swing-up":
            return (t1, t2, w1, w2), -1.0, height > 1.0
        across = math.sin(t1) + math.sin(t1 + t2)
        up = height - 2.0
        reward = -self.distance_penalty * math.sqrt(across * across + up * up)
        return (t1, t2, w1, w2), reward, False

    def info_one(self, state: tuple[float, ...]) -> dict[str, Any]:
        t1, t2 = state[0], state[1]
        return {
            "foot": np.array([math.sin(t1) + math.sin(t1 + t2), -math.cos(t1) - math.cos(t1 + t2)])
        }

    def frame(self, state: FloatArray, path: FloatArray | None = None) -> NDArray[np.uint8]:
        """Both links (blue) and joints (yellow) from the pivot, as Gymnasium draws them;
        swing-up: the goal line at foot height 1; handstand: the target foot position (red)."""
        canvas = Canvas(500, 500, scale=500 / 4.4)
        if self.reward_mode == "swing-up":
            canvas.line((-2.2, 1.0), (2.2, 1.0), (0, 0, 0), 2)
        else:
            canvas.circle((0.0, 2.0), 10, (220, 50, 50))
        t1, t2 = float(state[0]), float(state[1])
        elbow = (math.sin(t1), -math.cos(t1))
        foot = (elbow[0] + math.sin(t1 + t2), elbow[1] - math.cos(t1 + t2))
        for start, end in (((0.0, 0.0), elbow), (elbow, foot)):
            canvas.bar(start, end, 0.2, (0, 204, 204))
            canvas.circle(start, 10, (204, 204, 0))
        canvas.circle(foot, 6, (0, 90, 90))
        return canvas.to_array()

    def info(self, state: FloatArray) -> dict[str, FloatArray]:
        return {"foot": foot_position(state)}

    def observation_box(self) -> tuple[FloatArray, FloatArray]:
        """The state bounds: θ1, θ2 ∈ ±π, θ̇1 ∈ ±4π, θ̇2 ∈ ±9π."""
        high = np.array([np.pi, np.pi, MAX_VEL_1, MAX_VEL_2])
        return -high, high

    def typical_box(self) -> tuple[FloatArray, FloatArray]:
        """The angles' full turn and half the velocity bounds (swings reach further rarely)."""
        high = np.array([np.pi, np.pi, MAX_VEL_1 / 2, MAX_VEL_2 / 2])
        return -high, high

    def reference_controller(self) -> Controller:
        """:func:`energy_pumping`."""
        return energy_pumping

    def query_starts(self, n: int, rng: np.random.Generator) -> FloatArray:
        """P̂0 for the acrobot: both angles uniform on [−π, π), both rates uniform on [−2, 2]."""
        angles = rng.uniform(-np.pi, np.pi, (n, 2))
        return np.concatenate([angles, rng.uniform(-2.0, 2.0, (n, 2))], axis=1)


class AcrobotEnv(CoreEnv):
    """
    ## Description

    A two-link under-actuated robot hanging from a fixed pivot; torque acts only at the hip
    (Sutton & Barto 1998; thesis sec. 5.3.3 and 6.4.1). Dynamics, integration (one RK4 step
    of 0.2 s per action), angle wrapping and velocity bounds are those of Gymnasium's
    ``Acrobot-v1`` ("book" equations, no torque noise).

    ## Action Space

    ``Discrete(3)``: torque −1, 0, +1 at the hip.

    ## Observation Space

    ``Box(float64, (4,))``: the raw state (θ1, θ2, θ̇1, θ̇2) with θ in [−π, π],
    |θ̇1| ≤ 4π, |θ̇2| ≤ 9π (Gymnasium observes cosines and sines instead).

    ## Rewards

    - ``"swing-up"`` (ch. 5): −1 per step.
    - ``"handstand"`` (ch. 6): −``distance_penalty`` × ‖foot − (0, 2)‖ per step, the distance
      of the foot from its handstand position.

    ## Starting State

    Each state variable ~ U(−0.1, 0.1).

    ## Episode End

    ``"swing-up"``: terminated when the foot height −cos θ1 − cos(θ1 + θ2) exceeds 1.
    ``"handstand"``: never terminated. Both truncate after ``max_steps``.

    ## Arguments

    - ``reward_mode`` (str, default ``"swing-up"``): ``"swing-up"`` or ``"handstand"``.
    - ``max_steps`` (int, default 500): episode cap (Gymnasium's; the thesis gives none).
    - ``distance_penalty`` (float, default 1.0, ours): the handstand penalty per unit
      distance.
    - ``render_mode`` (``None``, ``"rgb_array"`` or ``"human"``).

    The policy features φ(s) are :func:`acrobot_features`.
    """

    metadata = env_metadata(AcrobotCore)

    def __init__(
        self,
        reward_mode: str = "swing-up",
        max_steps: int = 500,
        distance_penalty: float = 1.0,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(
            AcrobotCore(
                reward_mode=reward_mode, max_steps=max_steps, distance_penalty=distance_penalty
            ),
            render_mode,
        )
