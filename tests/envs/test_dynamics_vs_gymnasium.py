"""Where our dynamics follow Gymnasium's, they agree with Gymnasium's own envs to 1e-10."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from bayesrl.envs import AcrobotCore, CartPoleCore, MountainCarCore

TOL = 1e-10


def _gym_env(env_id: str) -> gym.Env:
    # The raw env: no order enforcing or passive checker between us and the equations.
    return gym.make(env_id).unwrapped


@pytest.mark.parametrize("seed", range(5))
def test_acrobot_matches_acrobot_v1(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ours = AcrobotCore()
    theirs = _gym_env("Acrobot-v1")
    theirs.reset(seed=seed)
    state = rng.uniform(-np.pi, np.pi, size=(1, 4)) * np.array([1, 1, 0.5, 0.5])
    theirs.state = state[0].copy()
    for a in rng.integers(0, 3, size=300):
        _, _, terminated, _, _ = theirs.step(int(a))
        state = ours.step(state, np.array([a]), rng).state
        np.testing.assert_allclose(state[0], theirs.state, rtol=0, atol=TOL)
        if terminated:
            break


@pytest.mark.parametrize("seed", range(5))
def test_cartpole_matches_cartpole_v1_equations(seed: int) -> None:
    """CartPole-v1 pushes with ±10 N; our continuous core with a 10 N bound and a = ±1."""
    rng = np.random.default_rng(seed)
    ours = CartPoleCore(force_bound=10.0, max_steps=10_000)
    theirs = _gym_env("CartPole-v1")
    theirs.reset(seed=seed)
    state = np.append(rng.uniform(-0.05, 0.05, size=4), 0.0)[None]
    theirs.state = state[0, :4].copy()
    steps = 0
    for _ in range(500):
        # A noisy stabilising rule keeps episodes long enough to exercise the equations.
        push = int(state[0, 2] + 0.5 * state[0, 3] + 0.1 * rng.standard_normal() > 0)
        _, _, terminated, _, _ = theirs.step(push)
        result = ours.step(state, np.array([[1.0 if push else -1.0]]), rng)
        state = result.state
        np.testing.assert_allclose(state[0, :4], theirs.state, rtol=0, atol=TOL)
        assert bool(result.terminated[0]) == terminated
        steps += 1
        if terminated:
            break
    assert steps > 50


@pytest.mark.parametrize("seed", range(5))
def test_mountain_car_matches_mountain_car_v0(seed: int) -> None:
    """Our action 0 (push left) is Gymnasium's 0, our 1 (push right) is Gymnasium's 2."""
    rng = np.random.default_rng(seed)
    ours = MountainCarCore()
    theirs = _gym_env("MountainCar-v0")
    theirs.reset(seed=seed)
    state = np.array([[rng.uniform(-0.6, -0.4), 0.0]])
    theirs.state = state[0].copy()
    for _ in range(400):
        # Pump energy with occasional random pushes: reaches both the wall and the goal.
        a = int(state[0, 1] >= 0) if rng.random() < 0.9 else int(rng.integers(2))
        _, _, terminated, _, _ = theirs.step(2 * a)
        result = ours.step(state, np.array([a]), rng)
        state = result.state
        np.testing.assert_allclose(state[0], theirs.state, rtol=0, atol=TOL)
        assert bool(result.terminated[0]) == terminated
        if terminated:
            break
    assert terminated, "the pumping controller should reach the goal within 400 steps"


def test_mountain_car_left_wall_matches() -> None:
    """Hitting the left wall clips x to -1.2 and zeroes v, in both implementations."""
    ours = MountainCarCore()
    theirs = _gym_env("MountainCar-v0")
    theirs.reset(seed=0)
    state = np.array([[-1.19, -0.05]])
    theirs.state = state[0].copy()
    theirs.step(0)
    state = ours.step(state, np.array([0]), None).state
    np.testing.assert_array_equal(state[0], [-1.2, 0.0])
    np.testing.assert_array_equal(theirs.state, [-1.2, 0.0])
