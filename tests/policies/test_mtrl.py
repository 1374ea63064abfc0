"""Planning and the alg. 3 agent: shortest paths by hand, VI against Dijkstra, transfer."""

from __future__ import annotations

import numpy as np
import pytest

from bayesrl.envs.colored_maze import (
    MazeTask,
    MTRLTaskDistribution,
    TabularMaze,
    optimal_return,
    shortest_path_controller,
    shortest_path_values,
    transition_table,
    value_iteration,
)
from bayesrl.inference.mdp_mixture import Hierarchy
from bayesrl.policies.mtrl import AgentSettings, MTRLLearner, greedy_action, prior_for, run_task

# A 4x4 maze: every cell costs 1 except a wall of cost 20 on column 1, rows 0-2.
#   S 20  1  1
#   1 20  1  1
#   1 20  1  1
#   1  1  1  G
HAND_COST = np.ones(16)
HAND_COST[[1, 5, 9]] = 20.0


def test_value_iteration_finds_the_hand_shortest_path() -> None:
    nxt = transition_table(4)
    v = value_iteration(nxt, -HAND_COST, goal=15)
    # Around the wall: down 3, right 3 = 6 cells of cost 1.
    assert v[0] == pytest.approx(-6.0)
    # From (0, 2): down 3, right 1 = 4 cells; crossing the wall is never cheaper.
    assert v[2] == pytest.approx(-4.0)
    # Start just left of the wall: (1, 0) goes down 2, right 3 = 5.
    assert v[4] == pytest.approx(-5.0)
    np.testing.assert_allclose(shortest_path_values(nxt, HAND_COST, 15), v)


def test_greedy_walk_follows_the_shortest_path() -> None:
    nxt = transition_table(4)
    v = shortest_path_values(nxt, HAND_COST, 15)
    cell, path = 0, []
    while cell != 15:
        cell = int(nxt[cell, greedy_action(nxt, -HAND_COST, v, cell)])
        path.append(cell)
    assert path == [4, 8, 12, 13, 14, 15]


def test_dijkstra_equals_value_iteration_on_random_costs() -> None:
    rng = np.random.default_rng(0)
    nxt = transition_table(12)
    cost = rng.uniform(0.1, 5.0, size=144)
    np.testing.assert_allclose(
        shortest_path_values(nxt, cost, 77), value_iteration(nxt, -cost, 77), atol=1e-9
    )
    discounted = value_iteration(nxt, -cost, 77, gamma=0.9)
    assert np.all(discounted >= value_iteration(nxt, -cost, 77) - 1e-9)


def test_undiscounted_value_iteration_rejects_positive_rewards() -> None:
    with pytest.raises(ValueError, match="negative"):
        value_iteration(transition_table(3), np.ones(9), goal=8)


def _task(size: int = 8, seed: int = 0, domain: int = 1) -> tuple[MazeTask, MTRLTaskDistribution]:
    dist = MTRLTaskDistribution(domain=domain, size=size, n_colors=3, n_classes=2, seed=seed)
    return dist.sample_tasks(1, np.random.default_rng(seed))[0], dist


def test_reference_controller_earns_the_optimal_return() -> None:
    task, _ = _task()
    core = task.core()
    controller = shortest_path_controller(core)
    rng = np.random.default_rng(0)
    state, total = core.reset(1, rng), 0.0
    mean = task.maze.expected_reward(task.weights)
    for _ in range(100):
        result = core.step(state, controller(core.observe(state), rng), rng)
        state = result.state
        total += mean[task.maze.cell(*state[0])]
        if result.terminated[0]:
            break
    assert result.terminated[0]
    assert total == pytest.approx(optimal_return(task))


def test_agent_that_knows_the_class_is_optimal_at_once() -> None:
    """With Ψ̂ one class centred on the true w, the first episode is the least-cost path."""
    task, dist = _task()
    prior = prior_for(dist)
    known = Hierarchy(
        means=task.weights[None],
        variances=np.full((1, dist.dim), 1e-8),
        counts=np.ones(1),
        alpha=1.0,
        prior=prior,
        aux_classes=0,
    )
    out = run_task(task, known, AgentSettings(episodes=2), np.random.default_rng(0), domain=1)
    assert out.expected_returns[0] == pytest.approx(out.optimal)
    assert out.steps_to_optimal() == out.steps[0]
    # M̂ comes from the task's own data under G0 (not from the known class): far closer to
    # the true w than G0's mean, but not equal to it.
    error = np.sqrt(np.mean((out.estimate - task.weights) ** 2))
    assert error < 0.75 * np.sqrt(np.mean((prior.mean_loc - task.weights) ** 2))
    assert error > 1e-3


def test_goal_prior_on_the_goal_cell_finds_it_directly() -> None:
    task, dist = _task(size=10, domain=2)
    prior = prior_for(dist)
    goal_rc = task.maze.coordinates(task.maze.goal).astype(float)
    known = Hierarchy(
        means=np.concatenate([task.weights, goal_rc])[None],
        variances=np.concatenate([np.full(dist.dim, 1e-8), [0.05, 0.05]])[None],
        counts=np.ones(1),
        alpha=1.0,
        prior=prior,
        aux_classes=0,
    )
    out = run_task(task, known, AgentSettings(episodes=1), np.random.default_rng(0), domain=2)
    assert out.expected_returns[0] == pytest.approx(out.optimal)
    np.testing.assert_array_equal(out.estimate[-2:], goal_rc)
    uninformed = run_task(
        task,
        Hierarchy.uninformed(prior),
        AgentSettings(episodes=1),
        np.random.default_rng(0),
        domain=2,
    )
    assert uninformed.steps[0] > out.steps[0]  # it has to search for the goal


def test_pooled_learner_pools_the_estimates() -> None:
    dist = MTRLTaskDistribution(domain=1, size=6, n_colors=2, n_classes=2, seed=1)
    tasks = dist.sample_tasks(3, np.random.default_rng(1))
    learner = MTRLLearner("pooled", prior_for(dist), 1, AgentSettings(episodes=3))
    rng = np.random.default_rng(2)
    for t in tasks:
        learner.learn(t, rng)
    np.testing.assert_allclose(learner.hierarchy.means[0], np.mean(learner.estimates, axis=0))
    assert learner.classes_found(rng) == 1
    assert len(learner.evaluate(tasks[:1], rng, episodes=2)[0].returns) == 2


def test_bad_agent_settings() -> None:
    with pytest.raises(ValueError, match="k"):
        AgentSettings(k=0)
    with pytest.raises(ValueError, match="class_rule"):
        AgentSettings(class_rule="mode")  # type: ignore[arg-type]
    dist = MTRLTaskDistribution(domain=1, size=6, n_colors=2, n_classes=2)
    with pytest.raises(ValueError, match="agent"):
        MTRLLearner("greedy", prior_for(dist), 1, AgentSettings())


def test_tabular_maze_rejects_bad_cells() -> None:
    with pytest.raises(ValueError, match="goal"):
        TabularMaze.from_colors(np.zeros((3, 3), dtype=int), 1, start=0, goal=9)


def test_no_negative_transfer_from_wrong_classes() -> None:
    """A task from a class the hierarchy has never seen: two confident, wrong classes with
    20 tasks between them. The class posterior moves to the auxiliary classes and the agent
    still reaches the least-cost path within the task, like the uninformed agent."""
    task, dist = _task(size=10, seed=3)
    prior = prior_for(dist)
    rng = np.random.default_rng(0)
    wrong = Hierarchy(
        means=np.stack([task.weights[::-1], np.roll(task.weights, 7)]),
        variances=np.full((2, dist.dim), 1e-4),
        counts=np.array([12.0, 8.0]),
        alpha=1.0,
        prior=prior,
        aux_classes=3,
    )
    settings = AgentSettings(episodes=6)
    informed = run_task(task, wrong, settings, rng, domain=1)
    uninformed = run_task(task, Hierarchy.uninformed(prior), settings, rng, domain=1)
    assert informed.class_probabilities[:2].sum() < 1e-6  # the wrong classes are rejected
    for out in (informed, uninformed):
        assert out.expected_returns[-1] >= out.optimal * 1.02
