"""Simulated steps per second: our envs and cores against Gymnasium's own, in one process.

1. Each batched core stepped with pre-drawn random actions at batch 1 and 1024; finished
   systems are reset in place, as a roll-out would.
2. A plain Gymnasium loop through ``gym.make`` (the user's view, with Gymnasium's default
   wrappers) over ours and over Gymnasium's version of the same domain: cart-pole
   (``CartPole-v1``; ours both discrete and continuous), mountain car (``MountainCar-v0``)
   and acrobot (``Acrobot-v1``), printed as ours / Gymnasium's steps per second.
3. ``gym.make_vec`` at 16 and 1024 sub-environments: our native vector cart-pole against
   Gymnasium's native one (``CartPole-v1``'s ``vector_entry_point``), env steps per second.

Ours and Gymnasium's are timed in alternation, best of ``TRIALS``, so that other work on the
machine weighs on both alike; the load average is printed first. The last line is the ratio
of batched cart-pole throughput at batch 1024 to Gymnasium's single ``CartPole-v1``
(target >= 50).

Run: ``.venv/bin/python benchmarks/bench_envs.py`` (or ``make bench``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

import bayesrl  # noqa: F401
from bayesrl.envs import ENVIRONMENTS, make_core

MIN_SECONDS = 1.0
LOOP_SECONDS = 0.5
TRIALS = 3


def core_steps_per_second(env_id: str, batch: int, seed: int = 0) -> float:
    core = make_core(env_id)
    rng = np.random.default_rng(seed)
    space = core.action_space
    space.seed(seed)
    pool = np.stack([np.asarray(space.sample()) for _ in range(4096)])
    state = core.reset(batch, rng)
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < MIN_SECONDS or steps < 20 * batch:
        idx = rng.integers(0, len(pool), size=batch)
        result = core.step(state, pool[idx], rng)
        state = result.state
        if result.terminated.any():
            state[result.terminated] = core.reset(int(result.terminated.sum()), rng)
        steps += batch
    return steps / elapsed


def gym_loop(env: gym.Env, actions: list[Any], seed: int = 0) -> float:
    """Steps per second of a plain ``step`` / ``reset`` loop over pre-drawn actions."""
    env.reset(seed=seed)
    n = len(actions)
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < LOOP_SECONDS:
        for i in range(1000):
            _, _, terminated, truncated, _ = env.step(actions[(steps + i) % n])
            if terminated or truncated:
                env.reset()
        steps += 1000
    return steps / elapsed


def vector_loop(envs: gym.vector.VectorEnv, seed: int = 0) -> float:
    """Env steps per second (sub-environments x calls) of a ``make_vec`` loop."""
    envs.reset(seed=seed)
    envs.action_space.seed(seed)
    pool = [envs.action_space.sample() for _ in range(64)]
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < LOOP_SECONDS:
        envs.step(pool[calls % len(pool)])
        calls += 1
    return calls * envs.num_envs / elapsed


def best_of(ours: Callable[[], float], theirs: Callable[[], float]) -> tuple[float, float]:
    """Best of ``TRIALS`` alternating timings of each."""
    a, b = [], []
    for _ in range(TRIALS):
        a.append(ours())
        b.append(theirs())
    return max(a), max(b)


def discrete_actions(n_actions: int, mapping: Callable[[int], Any] = int) -> list[Any]:
    rng = np.random.default_rng(0)
    return [mapping(a) for a in rng.integers(0, n_actions, 4096).tolist()]


def main() -> None:
    print("load average (1, 5, 15 min): " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    print(f"{'core':<24}{'batch 1 steps/s':>18}{'batch 1024 steps/s':>22}")
    results = {}
    for env_id in ENVIRONMENTS:
        results[env_id] = (core_steps_per_second(env_id, 1), core_steps_per_second(env_id, 1024))
        print(f"{env_id:<24}{results[env_id][0]:>18,.0f}{results[env_id][1]:>22,.0f}")

    print(f"\n{'gym.make loop':<36}{'ours steps/s':>14}{'gymnasium':>12}{'ratio':>8}")
    rng = np.random.default_rng(0)
    continuous = [np.array([a]) for a in rng.uniform(-1, 1, 4096)]
    pushes = discrete_actions(2)
    pairs = [
        (
            "cart-pole, discrete / CartPole-v1",
            lambda: gym_loop(gym.make("bayesrl/CartPole-v0", action_mode="discrete"),
                             discrete_actions(3)),
            lambda: gym_loop(gym.make("CartPole-v1"), pushes),
        ),
        (
            "cart-pole, continuous / CartPole-v1",
            lambda: gym_loop(gym.make("bayesrl/CartPole-v0"), continuous),
            lambda: gym_loop(gym.make("CartPole-v1"), pushes),
        ),
        (
            "mountain car / MountainCar-v0",
            lambda: gym_loop(gym.make("bayesrl/MountainCar-v0"), pushes),
            lambda: gym_loop(gym.make("MountainCar-v0"), discrete_actions(2, lambda a: 2 * a)),
        ),
        (
            "acrobot / Acrobot-v1",
            lambda: gym_loop(gym.make("bayesrl/Acrobot-v0"), discrete_actions(3)),
            lambda: gym_loop(gym.make("Acrobot-v1"), discrete_actions(3)),
        ),
    ]  # fmt: skip
    for n in (16, 1024):
        pairs.append(
            (
                f"make_vec cart-pole x{n} / CartPole-v1",
                lambda n=n: vector_loop(
                    gym.make_vec("bayesrl/CartPole-v0", num_envs=n, action_mode="discrete")
                ),
                lambda n=n: vector_loop(gym.make_vec("CartPole-v1", num_envs=n)),
            )
        )
    for label, ours, theirs in pairs:
        a, b = best_of(ours, theirs)
        print(f"{label:<36}{a:>14,.0f}{b:>12,.0f}{a / b:>8.2f}")

    baseline = max(gym_loop(gym.make("CartPole-v1"), pushes) for _ in range(TRIALS))
    print(f"\n{'gymnasium CartPole-v1':<24}{baseline:>18,.0f}")
    ratio = results["bayesrl/CartPole-v0"][1] / baseline
    print(f"bench_envs: batched cartpole / gymnasium cartpole = {ratio:.1f}")


if __name__ == "__main__":
    main()
