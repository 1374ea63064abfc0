"""Three-link planar arm reaching a target region (thesis sec. 5.3.5)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bayesrl.envs.core import BatchedCore, Controller, CoreEnv, StepResult
from bayesrl.utils import FloatArray, check_nonnegative, check_positive, check_positive_int

N_LINKS = 3


def tip_position(angles: FloatArray) -> FloatArray:
    """Forward kinematics of three unit links with relative joint angles ``... x 3``.

    Returns ``... x 2``; with all angles 0 the arm lies along the x axis, tip at (3, 0).
    """
    absolute = np.cumsum(angles, axis=-1)
    return np.stack([np.cos(absolute).sum(axis=-1), np.sin(absolute).sum(axis=-1)], axis=-1)


def planar_arm_features(obs: FloatArray) -> FloatArray:
    """φ(s) = (dx, dy), the tip minus the target centre (thesis sec. 5.3.5).

    All three joint controllers share these 2 features; with 2 torques each, the three
    softmax controllers have 12 parameters in all.
    """
    return np.asarray(obs, dtype=np.float64)[..., 6:8].copy()


def jacobian_transpose(
    obs: FloatArray, rng: np.random.Generator | None = None
) -> NDArray[np.int64]:
    """The reference controller: each joint torques along the sign of Jᵀ(target − tip).

    Joint velocities are damped towards the goal by braking when a joint already moves the
    right way fast enough, which keeps bang-bang chatter inside the goal radius.
    """
    absolute = np.cumsum(obs[:, :3], axis=1)
    # d tip / d θ_i = Σ_{j ≥ i} (−sin θ_abs_j, cos θ_abs_j)
    dx = -np.cumsum(np.sin(absolute)[:, ::-1], axis=1)[:, ::-1]
    dy = np.cumsum(np.cos(absolute)[:, ::-1], axis=1)[:, ::-1]
    to_target = -obs[:, 6:8]
    drive = dx * to_target[:, :1] + dy * to_target[:, 1:2]
    distance = np.linalg.norm(to_target, axis=1, keepdims=True)
    # Brake a joint whose velocity already exceeds what the remaining distance allows.
    speed_limit = 2.0 * distance
    braking = np.abs(obs[:, 3:6]) > speed_limit
    direction = np.where(braking, -np.sign(obs[:, 3:6]), np.sign(drive))
    return (direction > 0).astype(np.int64)


class PlanarArmCore(BatchedCore):
    """Batched 3-link arm: θ̇ ← damping·θ̇ + dt·τ, θ ← θ + dt·θ̇, angles wrapped to [−π, π).

    State = (θ1, θ2, θ3, θ̇1, θ̇2, θ̇3); observation appends (dx, dy). See
    :class:`PlanarArmEnv`.
    """

    observation_names: ClassVar[tuple[str, ...]] = (
        "theta1", "theta2", "theta3", "dtheta1", "dtheta2", "dtheta3", "dx", "dy"
    )  # fmt: skip

    name: ClassVar[str] = "arm"

    def __init__(
        self,
        target: tuple[float, float] = (1.0, 2.0),
        goal_radius: float = 0.1,
        goal_reward: float = 10.0,
        dt: float = 0.05,
        damping: float = 0.9,
        max_steps: int = 200,
        init_noise: float = 0.1,
    ) -> None:
        target_arr = np.asarray(target, dtype=np.float64)
        if target_arr.shape != (2,) or not np.all(np.isfinite(target_arr)):
            raise ValueError(f"target must be a finite (x, y) pair, got {target!r}")
        if np.linalg.norm(target_arr) > N_LINKS:
            raise ValueError(f"target must lie within reach (norm <= 3), got {target!r}")
        self.target = target_arr
        self.goal_radius = check_positive("goal_radius", goal_radius)
        self.goal_reward = check_nonnegative("goal_reward", goal_reward)
        self.dt = check_positive("dt", dt)
        if not 0.0 <= damping <= 1.0:
            raise ValueError(f"damping must lie in [0, 1], got {damping!r}")
        self.damping = float(damping)
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.init_noise = check_nonnegative("init_noise", init_noise)
        vmax = self.dt / (1.0 - self.damping) if self.damping < 1.0 else np.inf
        high = np.array([np.pi] * 3 + [vmax] * 3 + [2.0 * N_LINKS] * 2)
        self.observation_space = spaces.Box(low=-high, high=high, dtype=np.float64)
        self.action_space = spaces.MultiDiscrete([2, 2, 2])
        self.n_features = 2

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        n = check_positive_int("n", n)
        angles = rng.uniform(-self.init_noise, self.init_noise, size=(n, N_LINKS))
        return np.concatenate([angles, np.zeros((n, N_LINKS))], axis=1)

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        torque = 2.0 * action - 1.0  # 0 -> -1, 1 -> +1 for each joint
        velocity = self.damping * state[:, 3:] + self.dt * torque
        angles = state[:, :3] + self.dt * velocity
        angles = (angles + np.pi) % (2 * np.pi) - np.pi
        distance = np.linalg.norm(tip_position(angles) - self.target, axis=-1)
        reached = distance <= self.goal_radius
        reward = -distance + np.where(reached, self.goal_reward, 0.0)
        return StepResult(np.concatenate([angles, velocity], axis=1), reward, reached)

    def observe(self, state: FloatArray) -> FloatArray:
        return np.concatenate([state, tip_position(state[:, :3]) - self.target], axis=1)

    def features(self, obs: FloatArray) -> FloatArray:
        return planar_arm_features(obs)

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        return np.asarray(np.linalg.norm(obs[..., 6:8], axis=-1) <= self.goal_radius)

    def info(self, state: FloatArray) -> dict[str, FloatArray]:
        return {"tip": tip_position(state[:, :3])}

    def observation_box(self) -> tuple[FloatArray, FloatArray]:
        """Angles ±π, velocities within ±dt / (1 − damping), and (dx, dy) within the arm's
        reach, [−3 − target, 3 − target]."""
        velocity = self.observation_space.high[3:6]
        low = np.concatenate([np.full(3, -np.pi), -velocity, -N_LINKS - self.target])
        high = np.concatenate([np.full(3, np.pi), velocity, N_LINKS - self.target])
        return low, high

    def reference_controller(self) -> Controller:
        """:func:`jacobian_transpose`."""
        return jacobian_transpose


class PlanarArmEnv(CoreEnv):
    """
    ## Description

    Move the tip of a three-link planar arm (unit links, joints in series from a fixed base)
    into a circular target region (thesis sec. 5.3.5). The thesis gives no dynamics; ours
    follow common reacher templates: a damped, torque-driven velocity per joint.

    ## Action Space

    ``MultiDiscrete([2, 2, 2])``: for each joint, 0 applies torque −1 and 1 applies +1
    (three independent controllers).

    ## Observation Space

    ``Box(float64, (8,))``: relative joint angles θ1..3 in [−π, π), joint velocities θ̇1..3,
    and the tip's displacement (dx, dy) from the target centre.

    ## Transition

    θ̇ ← ``damping``·θ̇ + ``dt``·τ, θ ← θ + ``dt``·θ̇, angles wrapped.

    ## Rewards

    −‖tip − target‖ per step, plus ``goal_reward`` on reaching the goal region.

    ## Starting State

    Angles ~ U(−``init_noise``, ``init_noise``) (the arm stretched along the x axis),
    velocities 0.

    ## Episode End

    Terminated when ‖tip − target‖ ≤ ``goal_radius``; truncated after ``max_steps``.

    ## Arguments

    - ``target`` ((float, float), default (1.0, 2.0), ours): the target centre.
    - ``goal_radius`` (float, default 0.1), ``goal_reward`` (float, default 10).
    - ``dt`` (float, default 0.05), ``damping`` (float, default 0.9) (ours).
    - ``max_steps`` (int, default 200).
    - ``init_noise`` (float, default 0.1, ours).

    The policy features φ(s) are :func:`planar_arm_features`.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(PlanarArmCore(**kwargs))
