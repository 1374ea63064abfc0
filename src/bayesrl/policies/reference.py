"""Hand-written reference controllers: a sanity floor for each domain and the demo's baseline.

Each controller maps observations ``batch x obs_dim`` to actions for the core's action space.
They use knowledge of the physics that the learning algorithms do not have, so they show what
a competent policy achieves in each domain (and that the domain is solvable at all).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bayesrl.envs.acrobot import AcrobotCore
from bayesrl.envs.bicycle import BicycleCore
from bayesrl.envs.cartpole import CartPoleCore
from bayesrl.envs.core import BatchedCore, FloatArray
from bayesrl.envs.mountain_car import MountainCarCore
from bayesrl.envs.planar_arm import PlanarArmCore
from bayesrl.policies import learners
from bayesrl.policies.rollout import Trajectories

Controller = Callable[[FloatArray], NDArray[Any]]


def mountain_car_energy_pumping(obs: FloatArray) -> NDArray[np.int64]:
    """Push in the direction of motion (push right at rest): pumps energy every swing."""
    return (obs[:, 1] >= 0.0).astype(np.int64)


def acrobot_energy_pumping(obs: FloatArray) -> NDArray[np.int64]:
    """Hip torque against the upper link's angular velocity.

    The reaction torque on the upper link then acts with its swing and pumps energy; the
    foot clears the line in about 80 steps from rest.
    """
    return (1 - np.sign(obs[:, 2])).astype(np.int64)


def cartpole_pd(obs: FloatArray, force_bound: float = 5.0) -> FloatArray:
    """Linear state feedback F = 1·x + 2·ẋ + 30·ω + 5·ω̇ newtons, as the action F / F_max.

    The positive position gains are the non-minimum-phase sign: to bring the cart back the
    controller first lets the pole lean towards the centre.
    """
    gains = np.array([1.0, 2.0, 30.0, 5.0])
    return np.clip(obs[:, :4] @ gains / force_bound, -1.0, 1.0)[:, None]


def planar_arm_jacobian_transpose(obs: FloatArray) -> NDArray[np.int64]:
    """Each joint torques along the sign of Jᵀ(target − tip) (Jacobian-transpose reaching).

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


def bicycle_lean_correcting(obs: FloatArray) -> NDArray[np.int64]:
    """Steer into the fall: turn the handlebars towards a set point proportional to the lean.

    θ* = 2.5·ω + 0.5·ω̇ (radians); push torque towards θ* when the handlebar rate does not
    already carry it there, else do nothing.
    """
    omega, omega_dot, theta, theta_dot = obs[:, 0], obs[:, 1], obs[:, 2], obs[:, 3]
    target = 2.5 * omega + 0.5 * omega_dot
    error = target - (theta + 0.1 * theta_dot)
    action = np.full(len(obs), 4, dtype=np.int64)
    action[error > 0.002] = 1
    action[error < -0.002] = 0
    return action


def reference_controller(core: BatchedCore) -> Controller:
    """The reference controller for ``core``'s domain."""
    if isinstance(core, MountainCarCore):
        return mountain_car_energy_pumping
    if isinstance(core, AcrobotCore):
        return acrobot_energy_pumping
    if isinstance(core, CartPoleCore):
        if core.action_mode == "continuous":
            bound = core.force_bound
            return lambda obs: cartpole_pd(obs, bound)
        return lambda obs: (np.sign(cartpole_pd(obs)[:, 0]) + 1).astype(np.int64)
    if isinstance(core, PlanarArmCore):
        return planar_arm_jacobian_transpose
    if isinstance(core, BicycleCore):
        return bicycle_lean_correcting
    from bayesrl.envs.colored_maze import ColoredMazeCore

    if isinstance(core, ColoredMazeCore):
        from bayesrl.policies.mtrl import shortest_path_controller

        return shortest_path_controller(core)
    raise ValueError(f"no reference controller for {type(core).__name__}")


def run_controller(
    core: BatchedCore,
    controller: Controller,
    n_episodes: int,
    rng: np.random.Generator,
    horizon: int | None = None,
) -> Trajectories:
    """Run a deterministic controller ``obs -> actions`` for ``n_episodes`` in one batch."""
    return learners.run_controller(core, lambda obs, _: controller(obs), n_episodes, rng, horizon)
