"""Three-link planar arm reaching a target region (thesis sec. 5.3.5).

Two variants, chosen by :class:`PlanarArmCore`'s ``kinematics`` and ``reward_mode``:

- ``kinematics="forward", reward_mode="distance"`` (the default, ours, after common reacher
  templates): the tip is the forward kinematics of the joint angles and the reward is
  −‖tip − target‖. Neither is linear in the state, so MBOA's linear models (eq. 5.4) are
  only approximations.
- ``kinematics="linear", reward_mode="squared-distance"`` (the thesis's, sec. 5.3.5: "the
  transition and reward function of the arm task are linear functions"): the tip moves by
  the constant Jacobian of the rest pose :data:`LINEAR_REST_POSE`, so every next
  observation is linear in the observation and the torques, and the reward −‖tip − target‖²
  is linear in the squared next observation — both exactly in the span of MBOA's generic
  features. The thesis gives no equations; this is the linearisation of our arm about a rest
  pose at which its Jacobian has full rank.
"""

from __future__ import annotations

import itertools
import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bayesrl.envs.core import BatchedCore, Controller, CoreEnv, StepResult, env_metadata
from bayesrl.envs.rendering import Canvas
from bayesrl.utils import (
    FloatArray,
    check_choice,
    check_nonnegative,
    check_positive,
    check_positive_int,
)

N_LINKS = 3

KINEMATICS = ("forward", "linear")
REWARD_MODES = ("distance", "squared-distance")

#: Rest pose of the ``kinematics="linear"`` arm: the arm bent (−30°, +30°, +30°), tip at
#: (1 + √3, 0), at the default target's distance as the straight arm's tip (3, 0) is; its
#: Jacobian has rank 2 (the straight arm's has rank 1, which would pin the tip to a line).
LINEAR_REST_POSE = (-math.pi / 6, math.pi / 6, math.pi / 6)


def tip_position(angles: FloatArray) -> FloatArray:
    """Forward kinematics of three unit links with relative joint angles ``... x 3``.

    Returns ``... x 2``; with all angles 0 the arm lies along the x axis, tip at (3, 0).
    """
    absolute = np.cumsum(angles, axis=-1)
    return np.stack([np.cos(absolute).sum(axis=-1), np.sin(absolute).sum(axis=-1)], axis=-1)


def arm_jacobian(angles: FloatArray) -> FloatArray:
    """d tip / d θ of :func:`tip_position` at relative angles ``... x 3``: ``... x 2 x 3``.

    Column i is Σ_{j ≥ i} (−sin a_j, cos a_j), with a_j the absolute angle of link j.
    """
    absolute = np.cumsum(angles, axis=-1)
    dx = -np.cumsum(np.sin(absolute)[..., ::-1], axis=-1)[..., ::-1]
    dy = np.cumsum(np.cos(absolute)[..., ::-1], axis=-1)[..., ::-1]
    return np.stack([dx, dy], axis=-2)


def planar_arm_features(obs: FloatArray) -> FloatArray:
    """φ(s) = (dx, dy), the tip minus the target centre (thesis sec. 5.3.5).

    All three joint controllers share these 2 features; with 2 torques each, the three
    softmax controllers have 12 parameters in all.
    """
    return np.asarray(obs, dtype=np.float64)[..., 6:8].copy()


def jacobian_transpose(
    obs: FloatArray, rng: np.random.Generator | None = None, jacobian: FloatArray | None = None
) -> NDArray[np.int64]:
    """The reference controller: each joint torques along the sign of Jᵀ(target − tip).

    Joint velocities are damped towards the goal by braking when a joint already moves the
    right way fast enough, which keeps bang-bang chatter inside the goal radius.

    Args:
        obs: ``n x 8`` observations.
        rng: unused (the controller is deterministic).
        jacobian: the arm's ``2 x 3`` Jacobian when it is constant (``kinematics="linear"``);
            by default :func:`arm_jacobian` of the observed angles.
    """
    J = (
        arm_jacobian(obs[:, :3])
        if jacobian is None
        else np.broadcast_to(jacobian, (len(obs), 2, 3))
    )
    to_target = -obs[:, 6:8]
    drive = J[:, 0] * to_target[:, :1] + J[:, 1] * to_target[:, 1:2]
    distance = np.linalg.norm(to_target, axis=1, keepdims=True)
    # Brake a joint whose velocity already exceeds what the remaining distance allows.
    speed_limit = 2.0 * distance
    braking = np.abs(obs[:, 3:6]) > speed_limit
    direction = np.where(braking, -np.sign(obs[:, 3:6]), np.sign(drive))
    return (direction > 0).astype(np.int64)


class PlanarArmCore(BatchedCore):
    """Batched 3-link arm: θ̇ ← damping·θ̇ + dt·τ, θ ← θ + dt·θ̇.

    State = (θ1, θ2, θ3, θ̇1, θ̇2, θ̇3); observation appends (dx, dy), the tip minus the
    target. With ``kinematics="forward"`` the tip is :func:`tip_position` of the angles and
    the angles are wrapped to [−π, π); with ``kinematics="linear"`` the tip is
    tip(θ₀) + J(θ₀)(θ − θ₀) about the rest pose θ₀ = :data:`LINEAR_REST_POSE` and the angles
    are not wrapped, so the whole transition is linear (see the module docstring). See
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
        kinematics: str = "forward",
        reward_mode: str = "distance",
    ) -> None:
        self.kinematics = check_choice("kinematics", kinematics, KINEMATICS)
        self.reward_mode = check_choice("reward_mode", reward_mode, REWARD_MODES)
        target_arr = np.asarray(target, dtype=np.float64)
        if target_arr.shape != (2,) or not np.all(np.isfinite(target_arr)):
            raise ValueError(f"target must be a finite (x, y) pair, got {target!r}")
        if np.linalg.norm(target_arr) > N_LINKS:
            raise ValueError(f"target must lie within reach (norm <= 3), got {target!r}")
        self.target = target_arr
        self._target_x, self._target_y = float(target_arr[0]), float(target_arr[1])
        self.goal_radius = check_positive("goal_radius", goal_radius)
        self.goal_reward = check_nonnegative("goal_reward", goal_reward)
        self.dt = check_positive("dt", dt)
        if not 0.0 <= damping <= 1.0:
            raise ValueError(f"damping must lie in [0, 1], got {damping!r}")
        self.damping = float(damping)
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.init_noise = check_nonnegative("init_noise", init_noise)
        self.linear = self.kinematics == "linear"
        self.rest_pose = np.array(LINEAR_REST_POSE if self.linear else (0.0,) * N_LINKS)
        self.rest_tip = tip_position(self.rest_pose)
        #: The constant Jacobian of the linear arm (the forward arm's varies with θ).
        self.rest_jacobian = arm_jacobian(self.rest_pose)
        vmax = self.dt / (1.0 - self.damping) if self.damping < 1.0 else np.inf
        if self.linear:
            # Unwrapped angles move at most max_steps * dt * vmax from the start.
            swing = self.init_noise + self.max_steps * self.dt * vmax
            angle_high = np.abs(self.rest_pose) + swing
            tip_high = np.abs(self.rest_tip) + np.abs(self.rest_jacobian).sum(axis=1) * swing
            tip_high = tip_high + np.abs(self.target)
        else:
            angle_high = np.full(N_LINKS, np.pi)
            tip_high = np.full(2, 2.0 * N_LINKS)
        high = np.concatenate([angle_high, [vmax] * 3, tip_high])
        self.observation_space = spaces.Box(low=-high, high=high, dtype=np.float64)
        self.action_space = spaces.MultiDiscrete([2, 2, 2])
        self.n_features = 2

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        n = check_positive_int("n", n)
        angles = rng.uniform(-self.init_noise, self.init_noise, size=(n, N_LINKS))
        if self.linear:
            angles = angles + self.rest_pose
        return np.concatenate([angles, np.zeros((n, N_LINKS))], axis=1)

    def tip(self, angles: FloatArray) -> FloatArray:
        """The tip of the arm at relative angles ``n x 3``: ``n x 2``; forward kinematics, or
        its linearisation about the rest pose with ``kinematics="linear"``."""
        if not self.linear:
            return tip_position(angles)
        # Written out term by term, in the order of _tip_one (bit-identical single path).
        (j00, j01, j02), (j10, j11, j12) = self.rest_jacobian.tolist()
        r1, r2, r3 = self.rest_pose.tolist()
        d1, d2, d3 = angles[:, 0] - r1, angles[:, 1] - r2, angles[:, 2] - r3
        x = self.rest_tip[0] + j00 * d1 + j01 * d2 + j02 * d3
        y = self.rest_tip[1] + j10 * d1 + j11 * d2 + j12 * d3
        return np.stack([x, y], axis=-1)

    def _reward(self, distance: FloatArray, reached: NDArray[np.bool_]) -> FloatArray:
        cost = distance * distance if self.reward_mode == "squared-distance" else distance
        return -cost + np.where(reached, self.goal_reward, 0.0)

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        torque = 2.0 * action - 1.0  # 0 -> -1, 1 -> +1 for each joint
        velocity = self.damping * state[:, 3:] + self.dt * torque
        angles = state[:, :3] + self.dt * velocity
        if not self.linear:
            angles = (angles + np.pi) % (2 * np.pi) - np.pi
        distance = np.linalg.norm(self.tip(angles) - self.target, axis=-1)
        reached = distance <= self.goal_radius
        reward = self._reward(distance, reached)
        return StepResult(np.concatenate([angles, velocity], axis=1), reward, reached)

    def observe(self, state: FloatArray) -> FloatArray:
        return np.concatenate([state, self.tip(state[:, :3]) - self.target], axis=1)

    # -- one system in Python floats: the same operations in the same order as ``step`` ----
    # The single-system state is the 6 state variables plus the tip (x, y) they imply.

    render_fps: ClassVar[int] = 20  # 1 / dt at the default dt

    def _tip_one(self, a1: float, a2: float, a3: float) -> tuple[float, float]:
        if self.linear:
            (j00, j01, j02), (j10, j11, j12) = self.rest_jacobian.tolist()
            r1, r2, r3 = self.rest_pose.tolist()
            d1, d2, d3 = a1 - r1, a2 - r2, a3 - r3
            x0, y0 = self.rest_tip.tolist()
            return (x0 + j00 * d1 + j01 * d2 + j02 * d3, y0 + j10 * d1 + j11 * d2 + j12 * d3)
        b2 = a1 + a2
        b3 = b2 + a3
        return (
            math.cos(a1) + math.cos(b2) + math.cos(b3),
            math.sin(a1) + math.sin(b2) + math.sin(b3),
        )

    def reset_one(self, rng: np.random.Generator) -> tuple[float, ...]:
        row = self.reset(1, rng)[0].tolist()
        return (*row, *self._tip_one(row[0], row[1], row[2]))

    def step_one(
        self, state: tuple[float, ...], action: Any, rng: np.random.Generator
    ) -> tuple[tuple[float, ...], float, bool]:
        a1, a2, a3, v1, v2, v3 = state[:6]
        u1, u2, u3 = action.tolist()
        damping, dt, two_pi = self.damping, self.dt, 2 * math.pi
        v1 = damping * v1 + dt * (2.0 * u1 - 1.0)
        v2 = damping * v2 + dt * (2.0 * u2 - 1.0)
        v3 = damping * v3 + dt * (2.0 * u3 - 1.0)
        a1, a2, a3 = a1 + dt * v1, a2 + dt * v2, a3 + dt * v3
        if not self.linear:
            a1 = (a1 + math.pi) % two_pi - math.pi
            a2 = (a2 + math.pi) % two_pi - math.pi
            a3 = (a3 + math.pi) % two_pi - math.pi
        tx, ty = self._tip_one(a1, a2, a3)
        dx, dy = tx - self._target_x, ty - self._target_y
        distance = math.sqrt(dx * dx + dy * dy)
        reached = distance <= self.goal_radius
        cost = distance * distance if self.reward_mode == "squared-distance" else distance
        reward = -cost + (self.goal_reward if reached else 0.0)
        return (a1, a2, a3, v1, v2, v3, tx, ty), reward, reached

    def observe_one(self, state: tuple[float, ...]) -> FloatArray:
        return np.array((*state[:6], state[6] - self._target_x, state[7] - self._target_y))

    def info_one(self, state: tuple[float, ...]) -> dict[str, Any]:
        return {"tip": np.array(state[6:8])}

    def state_row(self, state: tuple[float, ...]) -> FloatArray:
        return np.array(state[:6])

    def from_row(self, row: FloatArray) -> tuple[float, ...]:
        values = np.asarray(row, dtype=np.float64).tolist()
        return (*values, *self._tip_one(values[0], values[1], values[2]))

    def frame(self, state: FloatArray, path: FloatArray | None = None) -> NDArray[np.uint8]:
        """The arm from its base (grey links, yellow joints, blue tip) and the goal disc
        (green) around the target, the tip's path in light blue.

        The links are drawn by forward kinematics; with ``kinematics="linear"`` the blue tip
        and its path are the linear model's tip, which leaves the last link's end as the
        pose moves away from the rest pose."""
        canvas = Canvas(500, 500, scale=500 / 6.6)
        canvas.circle((0.0, 0.0), 3.0 * canvas.scale, (235, 235, 235))  # the reach
        canvas.circle(self.target, max(4.0, self.goal_radius * canvas.scale), (60, 180, 75))
        if path is not None and len(path) > 1:
            canvas.polyline(self.tip(np.asarray(path)[:, :3]), (150, 190, 240), 2)
        absolute = np.cumsum(np.asarray(state[:3], dtype=float))
        joints = np.concatenate(
            [np.zeros((1, 2)), np.cumsum(np.stack([np.cos(absolute), np.sin(absolute)], 1), 0)]
        )
        for start, end in itertools.pairwise(joints):
            canvas.bar(start, end, 0.12, (90, 90, 90))
            canvas.circle(start, 7, (230, 190, 30))
        canvas.circle(self.tip(np.asarray(state, dtype=float)[None, :3])[0], 6, (30, 80, 200))
        return canvas.to_array()

    def features(self, obs: FloatArray) -> FloatArray:
        return planar_arm_features(obs)

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        return np.asarray(np.linalg.norm(obs[..., 6:8], axis=-1) <= self.goal_radius)

    def info(self, state: FloatArray) -> dict[str, FloatArray]:
        return {"tip": self.tip(state[:, :3])}

    def observation_box(self) -> tuple[FloatArray, FloatArray]:
        """Angles within ±π of the rest pose (wrapped angles for the forward arm), velocities
        within ±dt / (1 − damping), and (dx, dy) within the forward arm's reach,
        [−3 − target, 3 − target]. The linear arm gets the same box about its rest pose;
        its observation space is far looser (what an episode could reach if every joint
        kept turning one way)."""
        velocity = self.observation_space.high[3:6]
        low = np.concatenate([self.rest_pose - np.pi, -velocity, -N_LINKS - self.target])
        high = np.concatenate([self.rest_pose + np.pi, velocity, N_LINKS - self.target])
        return low.astype(np.float64), high.astype(np.float64)

    def reference_controller(self) -> Controller:
        """:func:`jacobian_transpose`, with the constant Jacobian of the linear arm."""
        if not self.linear:
            return jacobian_transpose
        jacobian = self.rest_jacobian

        def linear_reference(
            obs: FloatArray, rng: np.random.Generator | None = None
        ) -> NDArray[np.int64]:
            return jacobian_transpose(obs, rng, jacobian)

        return linear_reference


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

    θ̇ ← ``damping``·θ̇ + ``dt``·τ, θ ← θ + ``dt``·θ̇, angles wrapped. The tip is the forward
    kinematics of the angles (``kinematics="forward"``), or its linearisation about the rest
    pose θ₀ = (−π/6, π/6, π/6), tip(θ₀) + J(θ₀)(θ − θ₀), with the angles not wrapped
    (``kinematics="linear"``, the thesis's linear arm).

    ## Rewards

    −‖tip − target‖ (``reward_mode="distance"``) or −‖tip − target‖² (``"squared-distance"``,
    linear in the squared observation) per step, plus ``goal_reward`` on reaching the goal
    region.

    ## Starting State

    Angles ~ U(−``init_noise``, ``init_noise``) about the rest pose (all zero, the arm
    stretched along the x axis; θ₀ for the linear arm), velocities 0.

    ## Episode End

    Terminated when ‖tip − target‖ ≤ ``goal_radius``; truncated after ``max_steps``.

    ## Arguments

    - ``target`` ((float, float), default (1.0, 2.0), ours): the target centre.
    - ``goal_radius`` (float, default 0.1), ``goal_reward`` (float, default 10).
    - ``dt`` (float, default 0.05), ``damping`` (float, default 0.9) (ours).
    - ``max_steps`` (int, default 200).
    - ``init_noise`` (float, default 0.1, ours).
    - ``kinematics`` (``"forward"``, the default, ours, or ``"linear"``, the thesis's).
    - ``reward_mode`` (``"distance"``, the default, or ``"squared-distance"``).
    - ``render_mode`` (``None``, ``"rgb_array"`` or ``"human"``).

    The policy features φ(s) are :func:`planar_arm_features`.
    """

    metadata = env_metadata(PlanarArmCore)

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(PlanarArmCore(**kwargs), render_mode)
