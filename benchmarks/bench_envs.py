"""Simulated steps per second of each batched core, against Gymnasium's CartPole-v1.

Each core is stepped with pre-drawn random actions at batch 1 and 1024; finished systems are
reset in place, as a roll-out would. Gymnasium's own ``CartPole-v1`` (through ``gym.make``,
as a user would step it) is timed in the same run, in a plain Python loop. The last line is
the ratio of batched cart-pole throughput at batch 1024 to Gymnasium's (target >= 50).

Run: ``.venv/bin/python benchmarks/bench_envs.py`` (or ``make bench``).
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

import bayesrl  # noqa: F401
from bayesrl.envs import ENVIRONMENTS, make_core

MIN_SECONDS = 1.0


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


def gymnasium_cartpole_steps_per_second(seed: int = 0) -> float:
    env = gym.make("CartPole-v1")
    env.reset(seed=seed)
    env.action_space.seed(seed)
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < MIN_SECONDS:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
        steps += 1
    return steps / elapsed


def main() -> None:
    print(f"{'core':<24}{'batch 1 steps/s':>18}{'batch 1024 steps/s':>22}")
    results = {}
    for env_id in ENVIRONMENTS:
        results[env_id] = (core_steps_per_second(env_id, 1), core_steps_per_second(env_id, 1024))
        print(f"{env_id:<24}{results[env_id][0]:>18,.0f}{results[env_id][1]:>22,.0f}")
    baseline = gymnasium_cartpole_steps_per_second()
    print(f"{'gymnasium CartPole-v1':<24}{baseline:>18,.0f}")
    ratio = results["bayesrl/CartPole-v0"][1] / baseline
    print(f"bench_envs: batched cartpole / gymnasium cartpole = {ratio:.1f}")


if __name__ == "__main__":
    main()
