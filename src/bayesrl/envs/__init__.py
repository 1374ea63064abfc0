"""Gymnasium environments of the thesis's benchmarks, each over a batched numpy core.

``import bayesrl`` registers them as ``bayesrl/<Name>-v0``, for ``gymnasium.make`` and, as
native vector environments over the batched core, ``gymnasium.make_vec``; :func:`make_core`
builds the batched core of the same environment for vectorised roll-outs.
"""

from __future__ import annotations

import functools
import importlib
from typing import Any

import gymnasium as gym

from bayesrl.envs.acrobot import AcrobotCore, AcrobotEnv, acrobot_features
from bayesrl.envs.battle import BattleCore, BattleEnv, BattleMap, BattleTrajectories
from bayesrl.envs.bicycle import BicycleCore, BicycleEnv, bicycle_features
from bayesrl.envs.cartpole import CartPoleCore, CartPoleEnv, cartpole_features
from bayesrl.envs.colored_maze import (
    ColoredMazeCore,
    ColoredMazeEnv,
    MTRLTaskDistribution,
    TabularMaze,
)
from bayesrl.envs.core import BatchedCore, CoreEnv, CoreVectorEnv, StepResult
from bayesrl.envs.mountain_car import MountainCarCore, MountainCarEnv, mountain_car_features
from bayesrl.envs.planar_arm import PlanarArmCore, PlanarArmEnv, planar_arm_features

#: The registry, one line per domain: id -> (module, Gymnasium env class, batched core class).
#: A domain is its module; registering it here is the only other change it needs.
REGISTRY: dict[str, tuple[str, str, str]] = {
    "bayesrl/MountainCar-v0": ("bayesrl.envs.mountain_car", "MountainCarEnv", "MountainCarCore"),
    "bayesrl/Acrobot-v0": ("bayesrl.envs.acrobot", "AcrobotEnv", "AcrobotCore"),
    "bayesrl/CartPole-v0": ("bayesrl.envs.cartpole", "CartPoleEnv", "CartPoleCore"),
    "bayesrl/PlanarArm-v0": ("bayesrl.envs.planar_arm", "PlanarArmEnv", "PlanarArmCore"),
    "bayesrl/Bicycle-v0": ("bayesrl.envs.bicycle", "BicycleEnv", "BicycleCore"),
    "bayesrl/ColoredMaze-v0": ("bayesrl.envs.colored_maze", "ColoredMazeEnv", "ColoredMazeCore"),
    "bayesrl/TacticalBattle-v0": ("bayesrl.envs.battle", "BattleEnv", "BattleCore"),
}


def _resolve(module: str, env: str, core: str) -> tuple[type[CoreEnv], type[BatchedCore]]:
    loaded = importlib.import_module(module)
    return getattr(loaded, env), getattr(loaded, core)


#: Registered id -> (Gymnasium env class, batched core class), resolved from :data:`REGISTRY`.
ENVIRONMENTS: dict[str, tuple[type[CoreEnv], type[BatchedCore]]] = {
    env_id: _resolve(*entry) for env_id, entry in REGISTRY.items()
}


def make_core(env_id: str, **kwargs: Any) -> BatchedCore:
    """The batched core of a registered environment, with the same keyword arguments.

    >>> core = make_core("bayesrl/MountainCar-v0", max_steps=200)
    >>> core.max_steps
    200
    """
    if env_id not in ENVIRONMENTS:
        raise ValueError(f"unknown environment {env_id!r}; expected one of {sorted(ENVIRONMENTS)}")
    return ENVIRONMENTS[env_id][1](**kwargs)


def make_vector_env(
    env_id: str, num_envs: int = 1, render_mode: str | None = None, **kwargs: Any
) -> CoreVectorEnv:
    """``num_envs`` systems of a registered environment as one native :class:`CoreVectorEnv`.

    What ``gymnasium.make_vec(env_id, num_envs=N, **kwargs)`` calls (the ``vector_entry_point``
    of every ``bayesrl/<Name>-v0``); ``kwargs`` are the environment's own arguments.

    >>> envs = make_vector_env("bayesrl/MountainCar-v0", num_envs=4)
    >>> envs.reset(seed=0)[0].shape
    (4, 2)
    """
    return CoreVectorEnv(make_core(env_id, **kwargs), num_envs, render_mode)


def register_envs() -> None:
    """Register every environment with Gymnasium (idempotent)."""
    for env_id, (env_cls, _) in ENVIRONMENTS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=f"{env_cls.__module__}:{env_cls.__name__}",
                vector_entry_point=functools.partial(make_vector_env, env_id),
            )


__all__ = [
    "ENVIRONMENTS",
    "REGISTRY",
    "AcrobotCore",
    "AcrobotEnv",
    "BatchedCore",
    "BattleCore",
    "BattleEnv",
    "BattleMap",
    "BattleTrajectories",
    "BicycleCore",
    "BicycleEnv",
    "CartPoleCore",
    "CartPoleEnv",
    "ColoredMazeCore",
    "ColoredMazeEnv",
    "CoreEnv",
    "CoreVectorEnv",
    "MTRLTaskDistribution",
    "MountainCarCore",
    "MountainCarEnv",
    "PlanarArmCore",
    "PlanarArmEnv",
    "StepResult",
    "TabularMaze",
    "acrobot_features",
    "bicycle_features",
    "cartpole_features",
    "make_core",
    "make_vector_env",
    "mountain_car_features",
    "planar_arm_features",
    "register_envs",
]
