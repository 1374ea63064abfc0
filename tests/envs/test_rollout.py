"""The roll-out engine: masking, bookkeeping, determinism, agreement with the policy."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from bayesrl.envs import CartPoleCore, MountainCarCore, make_core
from bayesrl.envs.rollout import Trajectories, rollout
from bayesrl.models.policy import SoftmaxPolicy, policy_for
from tests.conftest import ENV_IDS


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_masks_lengths_and_filler(env_id: str, rng) -> None:
    core = make_core(env_id, max_steps=150)
    policy = policy_for(core)
    traj = rollout(core, policy, rng.uniform(-1, 1, size=(3, policy.dim)), 4, rng)
    assert traj.n_episodes == 12
    lengths = traj.lengths
    assert lengths.max() == traj.rewards.shape[1]
    # Episodes end either in a terminal state or at the horizon, never in between.
    assert np.all(traj.terminated | (lengths == 150))
    for b in range(12):
        n = lengths[b]
        assert traj.mask[b, :n].all() and not traj.mask[b, n:].any()
        assert not np.any(traj.rewards[b, n:]) and not np.any(traj.log_probs[b, n:])
        np.testing.assert_array_equal(
            traj.observations[b, n:],
            traj.observations[b, n][None].repeat(traj.observations.shape[1] - n, 0),
        )


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_recorded_log_probs_match_the_policy(env_id: str, rng) -> None:
    core = make_core(env_id, max_steps=60)
    policy = policy_for(core)
    thetas = rng.uniform(-1, 1, size=(2, policy.dim))
    traj = rollout(core, policy, thetas, 3, rng)
    phi = core.features(traj.observations[:, :-1])
    theta_b = thetas[traj.theta_index][:, None, :]
    recomputed = policy.log_prob(theta_b, phi, traj.actions)
    np.testing.assert_allclose(np.where(traj.mask, recomputed, 0.0), traj.log_probs, atol=1e-12)


def test_replaying_actions_through_gymnasium_reproduces_the_episode(rng) -> None:
    """A rolled-out episode, replayed through the Gymnasium env, gives the same rewards."""
    core = CartPoleCore()
    policy = policy_for(core)
    traj = rollout(core, policy, np.array([0.5, 1.0, 8.0, 1.5]), 1, rng)
    env = gym.make("bayesrl/CartPole-v0").unwrapped
    env.reset(seed=0)
    env.state = np.append(traj.observations[0, 0], 0.0)
    for t in range(traj.lengths[0]):
        obs, reward, terminated, _, _ = env.step(policy.env_action(traj.actions[0, t]))
        np.testing.assert_allclose(obs, traj.observations[0, t + 1], atol=1e-12)
        assert reward == pytest.approx(traj.rewards[0, t])
    assert terminated == traj.terminated[0]


def test_returns_and_grouping_by_hand() -> None:
    rewards = np.array([[1.0, 2.0, 0.0], [-1.0, -1.0, -1.0], [3.0, 0.0, 0.0]])
    mask = rewards != 0
    traj = Trajectories(
        observations=np.zeros((3, 4, 1)),
        actions=np.zeros((3, 3), dtype=np.int64),
        rewards=rewards,
        log_probs=np.zeros((3, 3)),
        mask=mask,
        terminated=np.array([True, False, True]),
        theta=np.zeros((2, 1)),
        theta_index=np.array([0, 0, 1]),
    )
    np.testing.assert_allclose(traj.returns(), [3.0, -3.0, 3.0])
    np.testing.assert_allclose(traj.returns(0.5), [2.0, -1.75, 3.0])
    np.testing.assert_allclose(traj.mean_returns(), [0.0, 3.0])
    np.testing.assert_array_equal(traj.lengths, [2, 3, 1])


def test_same_seed_same_rollout_and_rows_follow_theta() -> None:
    core = MountainCarCore()
    policy = SoftmaxPolicy(n_features=8, n_actions=2)
    thetas = np.zeros((2, 16))
    thetas[1, 9] = 50.0  # action 1 (push right) gets a large weight on v: pumps energy
    a = rollout(core, policy, thetas, 5, np.random.default_rng(1))
    b = rollout(core, policy, thetas, 5, np.random.default_rng(1))
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.theta_index, [0] * 5 + [1] * 5)
    means = a.mean_returns()
    assert means[1] > means[0]


def test_bad_rollout_arguments(rng) -> None:
    core = MountainCarCore()
    policy = SoftmaxPolicy(n_features=8, n_actions=2)
    with pytest.raises(ValueError, match="theta must have shape"):
        rollout(core, policy, np.zeros(15), 1, rng)
    with pytest.raises(ValueError, match="n_episodes must be a positive integer"):
        rollout(core, policy, np.zeros(16), 0, rng)
    with pytest.raises(ValueError, match="horizon must be a positive integer"):
        rollout(core, policy, np.zeros(16), 1, rng, horizon=-3)
    with pytest.raises(ValueError, match=r"policy\.n_features must equal"):
        rollout(core, SoftmaxPolicy(n_features=4, n_actions=2), np.zeros(8), 1, rng)
    with pytest.raises(ValueError, match="gamma must lie in"):
        rollout(core, policy, np.zeros(16), 1, rng, horizon=3).returns(1.5)
