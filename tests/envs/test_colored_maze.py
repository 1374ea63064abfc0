"""The coloured maze (ch. 3): colour features, transitions, rewards and the MTRL generator."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from bayesrl.envs.colored_maze import (
    ColoredMazeCore,
    ColoredMazeEnv,
    MTRLTaskDistribution,
    color_features,
    discretised_goal_pmf,
    transition_table,
)

LAYOUT = np.array([[0, 1, 2], [2, 0, 1], [1, 2, 0]])


def test_color_features_by_hand() -> None:
    q = color_features(LAYOUT, n_colors=3).reshape(9, 5, 3)
    centre = q[4]  # cell (1, 1): itself 0, up 1, down 2, left 2, right 1
    assert centre.argmax(axis=1).tolist() == [0, 1, 2, 2, 1]
    assert centre.sum() == 5
    corner = q[8]  # cell (2, 2): itself 0, up 1, no down, left 2, no right
    assert corner.sum(axis=1).tolist() == [1, 1, 0, 1, 0]
    assert corner[0].argmax() == 0 and corner[1].argmax() == 1 and corner[3].argmax() == 2


def test_transitions_stay_put_at_the_edges() -> None:
    nxt = transition_table(3)
    assert nxt[0].tolist() == [0, 3, 0, 1]  # up and left hit the edge
    assert nxt[4].tolist() == [1, 7, 3, 5]
    assert nxt[8].tolist() == [5, 8, 7, 8]


def test_step_reward_is_w_dot_q_of_the_entered_cell() -> None:
    w = np.arange(15, dtype=float) / -10.0
    core = ColoredMazeCore(size=3, n_colors=3, weights=w, colors=LAYOUT, sigma=0.0, goal=(2, 2))
    rng = np.random.default_rng(0)
    state = core.reset(2, rng)
    result = core.step(state, np.array([3, 1]), rng)  # right to (0, 1); down to (1, 0)
    q = color_features(LAYOUT, 3)
    np.testing.assert_allclose(result.reward, [q[1] @ w, q[3] @ w])
    np.testing.assert_array_equal(result.state, [[0, 1], [1, 0]])
    at_goal = core.step(np.array([[2.0, 1.0]]), np.array([3]), rng)
    assert at_goal.terminated.tolist() == [True]


def test_reward_noise_has_sigma() -> None:
    core = ColoredMazeCore(size=3, n_colors=3, colors=LAYOUT, sigma=0.5)
    rng = np.random.default_rng(1)
    rewards = core.step(core.reset(20000, rng), np.full(20000, 3), rng).reward
    mean = core.maze.expected_reward(core.weights)[1]
    assert abs(rewards.mean() - mean) < 0.02
    assert abs(rewards.std() - 0.5) < 0.01


def test_gymnasium_make_and_reach_goal() -> None:
    env = gym.make("bayesrl/ColoredMaze-v0", size=3, n_colors=3, colors=LAYOUT, goal=(0, 2))
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [0.0, 0.0]
    _, _, terminated, _, _ = env.step(3)
    assert not terminated
    obs, _, terminated, _, _ = env.step(3)
    assert terminated and obs.tolist() == [0.0, 2.0]


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"size": 1}, "size"),
        ({"n_colors": 0}, "n_colors"),
        ({"weights": [1.0, 2.0]}, "weights"),
        ({"goal": (0, 0)}, "goal"),
        ({"goal": (5, 25)}, "goal"),
        ({"sigma": -1.0}, "sigma"),
        ({"size": 3, "colors": np.zeros((2, 2), dtype=int)}, "colors"),
    ],
)
def test_bad_arguments(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        ColoredMazeEnv(**kwargs)


def test_distribution_is_seeded_and_reports_true_classes() -> None:
    a = MTRLTaskDistribution(domain=2, size=8, n_colors=3, seed=4)
    b = MTRLTaskDistribution(domain=2, size=8, n_colors=3, seed=4)
    np.testing.assert_array_equal(a.class_weights, b.class_weights)
    ta = a.sample_tasks(30, np.random.default_rng(0))
    tb = b.sample_tasks(30, np.random.default_rng(0))
    assert [t.true_class for t in ta] == [t.true_class for t in tb]
    np.testing.assert_array_equal(ta[3].weights, tb[3].weights)
    assert {t.true_class for t in ta} <= set(range(4))
    assert all(t.maze.goal != t.maze.start for t in ta)
    # Every expected reward is a cost.
    assert all(t.maze.expected_reward(t.weights).max() < 0 for t in ta)


def test_class_frequencies_follow_the_class_weights() -> None:
    dist = MTRLTaskDistribution(domain=1, size=4, n_colors=2, n_classes=3, seed=2)
    tasks = dist.sample_tasks(2000, np.random.default_rng(3))
    freq = np.bincount([t.true_class for t in tasks], minlength=3) / 2000
    np.testing.assert_allclose(freq, dist.class_weights, atol=0.03)


def test_held_out_classes() -> None:
    dist = MTRLTaskDistribution(domain=1, size=4, n_colors=2, n_classes=3, seed=2)
    tasks = dist.sample_tasks(50, np.random.default_rng(0), classes=[2])
    assert {t.true_class for t in tasks} == {2}
    with pytest.raises(ValueError, match="classes"):
        dist.sample_tasks(2, np.random.default_rng(0), classes=[3])


def test_domain_two_goals_follow_the_class_pmf() -> None:
    dist = MTRLTaskDistribution(domain=2, size=6, n_colors=2, n_classes=2, seed=5)
    tasks = dist.sample_tasks(2000, np.random.default_rng(1), classes=[0])
    cls = dist.classes[0]
    pmf = discretised_goal_pmf(6, cls.goal_mean, cls.goal_var, exclude=0)
    freq = np.bincount([t.maze.goal for t in tasks], minlength=36) / 2000
    assert pmf[0] == 0
    np.testing.assert_allclose(freq, pmf, atol=0.03)


def test_bad_distribution_arguments() -> None:
    with pytest.raises(ValueError, match="domain"):
        MTRLTaskDistribution(domain=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="iw_dof"):
        MTRLTaskDistribution(iw_dof=1.0)
