"""Q-learning with a CMAC: the tile coder, the TD update by hand, mountain car solved."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import pytest
from gymnasium import spaces

from bayesrl.envs import MountainCarCore, make_core
from bayesrl.envs.core import BatchedCore, StepResult
from bayesrl.envs.rollout import simulate
from bayesrl.models.policy import policy_for
from bayesrl.policies.baselines.q_cmac import (
    QCMACSettings,
    TileQFunction,
    action_set,
    q_cmac,
)
from bayesrl.policies.learners import PolicySearchProblem
from bayesrl.policies.tile_coding import TileCoder
from tests.conftest import SINGLE_AGENT_ENV_IDS

# --- tile coder -------------------------------------------------------------------------


def test_tile_indices_by_hand() -> None:
    # 2 x 2 tiles on the unit square, 4 tilings, asymmetric displacement (1, 3): tiling i is
    # shifted by (i/4, 3i/4) mod 1 tile widths and has 3 x 3 tiles, indices i*9 + 3*c0 + c1.
    coder = TileCoder(low=[0.0, 0.0], high=[1.0, 1.0], n_tilings=4, n_tiles=2)
    np.testing.assert_array_equal(
        coder.tiling_offsets, [[0, 0], [0.25, 0.75], [0.5, 0.5], [0.75, 0.25]]
    )
    assert coder.n_features == 36
    obs = np.array([[0.3, 0.6], [1.0, 0.0], [5.0, -3.0]])
    # (0.3, 0.6) is (0.6, 1.2) in tile units: coordinates (0,1), (0,1), (1,1), (1,1).
    # (1.0, 0.0) is (2, 0): coordinate (2, 0) in every tiling; (5, -3) clips to it.
    np.testing.assert_array_equal(coder(obs), [[1, 10, 22, 31], [6, 15, 24, 33], [6, 15, 24, 33]])
    uniform = TileCoder(low=[0.0], high=[1.0], n_tilings=2, n_tiles=2, offsets="uniform")
    np.testing.assert_array_equal(uniform(np.array([[0.3], [0.8]])), [[0, 4], [1, 5]])


def test_one_tile_per_tiling_and_batch_shapes(rng) -> None:
    low, high = MountainCarCore().observation_box()
    coder = TileCoder(low, high, n_tilings=8, n_tiles=8)
    obs = rng.uniform(low - 0.1, high + 0.1, size=(500, 2))
    tiles = coder(obs)
    assert tiles.shape == (500, 8) and tiles.dtype == np.int64
    per_tiling = coder.tiles_per_tiling
    assert per_tiling == 81
    np.testing.assert_array_equal(tiles // per_tiling, np.broadcast_to(np.arange(8), (500, 8)))
    features = np.zeros((500, coder.n_features))
    np.put_along_axis(features, tiles, 1.0, axis=1)
    np.testing.assert_array_equal(features.sum(axis=1), 8)
    # Any leading batch shape, row for row the same as the flat batch.
    np.testing.assert_array_equal(coder(obs.reshape(50, 10, 2)).reshape(500, 8), tiles)


def test_neighbours_share_most_tiles_far_points_none(rng) -> None:
    low, high = np.array([0.0, 0.0]), np.array([1.0, 1.0])
    coder = TileCoder(low, high, n_tilings=8, n_tiles=8)
    width = 1.0 / 8
    x = rng.uniform(0.0, 0.8, size=(4000, 2))
    near = x + np.array([0.05 * width, 0.0])
    shared = (coder(x) == coder(near)).sum(axis=1)
    # Along one axis the 8 tilings' boundaries are 1/8 tile apart: a shift of 0.05 tile
    # crosses one of them with probability 0.05 * 8 = 0.4 and never two.
    assert shared.min() == 7
    assert abs(shared.mean() - 7.6) < 0.03
    far = x + np.array([0.0, 1.01 * width])
    assert not np.any(coder(x) == coder(far))


def test_hashed_coder_is_deterministic_and_in_range(rng) -> None:
    coder = TileCoder(-np.ones(8), np.ones(8), n_tilings=8, n_tiles=6, memory_size=1000)
    obs = rng.uniform(-1, 1, size=(300, 8))
    tiles = coder(obs)
    assert coder.n_features == 1000 and tiles.shape == (300, 8)
    assert tiles.min() >= 0 and tiles.max() < 1000
    np.testing.assert_array_equal(tiles, coder(obs.copy()))
    # Hashing spreads tiles over the memory: 2400 keys fill most of 1000 slots.
    assert len(np.unique(tiles)) > 850


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n_tiles": 0}, "n_tiles"),
        ({"n_tiles": [4, 4]}, "n_tiles"),
        ({"n_tilings": 0}, "n_tilings"),
        ({"offsets": "random"}, "offsets"),
        ({"memory_size": -1}, "memory_size"),
        ({"high": [0.0]}, "low must lie below high"),
    ],
)
def test_tile_coder_rejects_bad_arguments(kwargs: dict[str, Any], field: str) -> None:
    args: dict[str, Any] = {"low": [0.0], "high": [1.0], "n_tilings": 2, "n_tiles": 2}
    with pytest.raises(ValueError, match=field):
        TileCoder(**(args | kwargs))


# --- the Q-learning update ----------------------------------------------------------------


def test_td_update_by_hand() -> None:
    coder = TileCoder(low=[0.0], high=[1.0], n_tilings=2, n_tiles=2, offsets="uniform")
    weights = np.arange(12.0).reshape(6, 2) / 10  # tile b, action a -> (2b + a) / 10
    q = TileQFunction(coder, weights.copy())
    s, s_next = coder(np.array([0.3])), coder(np.array([0.8]))  # tiles [0, 4], [1, 5]
    np.testing.assert_allclose(q.values(s), [0.0 + 0.8, 0.1 + 0.9])
    np.testing.assert_allclose(q.values(s_next), [0.2 + 1.0, 0.3 + 1.1])
    reward, gamma, step = -1.0, 0.9, 0.25
    target = reward + gamma * q.values(s_next).max()  # -1 + 0.9 * 1.4 = 0.26
    delta = q.td_update(s, 1, target, step)
    assert delta == pytest.approx(0.26 - 1.0)
    expected = weights.copy()
    expected[[0, 4], 1] += step * (0.26 - 1.0)
    np.testing.assert_allclose(q.weights, expected)
    np.testing.assert_allclose(q.values(s), [0.8, 1.0 + 2 * step * (0.26 - 1.0)])
    # A tile listed twice (a hash collision) is a feature of value 2: its weight moves twice.
    q.td_update(np.array([3, 3]), 0, 0.0, step)
    assert q.weights[3, 0] == pytest.approx(expected[3, 0] * (1 - 2 * 2 * step))


class _OneStepCore(BatchedCore):
    """From x = 0.2 every action leads to x = 0.8 with reward −1 − a (terminal or not)."""

    observation_names: ClassVar[tuple[str, ...]] = ("x",)

    def __init__(self, terminal: bool) -> None:
        self.ends = terminal
        self.max_steps = 10
        self.n_features = 1
        self.observation_space = spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float64)
        self.action_space = spaces.Discrete(2)

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.full((n, 1), 0.2)

    def step(self, state: np.ndarray, action: Any, rng: np.random.Generator) -> StepResult:
        n = len(state)
        return StepResult(np.full((n, 1), 0.8), -1.0 - action, np.full(n, self.ends))

    def observe(self, state: np.ndarray) -> np.ndarray:
        return state

    def features(self, obs: np.ndarray) -> np.ndarray:
        return obs

    def terminal(self, obs: np.ndarray) -> np.ndarray:
        return np.full(obs.shape[:-1], self.ends) & (obs[..., 0] == 0.8)


@pytest.mark.parametrize("terminal", [False, True])
def test_one_transition_of_the_learner_by_hand(terminal: bool, rng) -> None:
    core = _OneStepCore(terminal)
    problem = PolicySearchProblem(core, policy_for(core), episodes=1, horizon=1)
    settings = QCMACSettings(
        n_tilings=2, n_tiles=4, learning_rate=0.5, discount=0.9, epsilon=0.0,
        initial_value=2.0, low=(0.0,), high=(1.0,),
    )  # fmt: skip
    (checkpoint,) = q_cmac(problem, settings, rng)
    controller = checkpoint.controller
    q_s, q_next = controller.values(np.array([[0.2]]))[0], controller.values(np.array([[0.8]]))[0]
    a = int(np.argmin(q_s))  # the one action taken; both start at Q = 2
    # x = 0.2 and 0.8 share no tile (4 tiles of width 0.25), so Q(s') keeps its start value.
    # Terminal: target = r. Truncated by the horizon: target = r + 0.9 * max Q(s') = r + 1.8.
    target = (-1.0 - a) + (0.0 if terminal else 0.9 * 2.0)
    delta = target - 2.0
    np.testing.assert_allclose(q_s[a], 2.0 + 0.5 * delta)
    np.testing.assert_allclose(q_s[1 - a], 2.0)
    np.testing.assert_allclose(q_next, [2.0, 2.0])
    changed = controller.q.weights != 1.0  # every weight starts at 2 / n_tilings
    assert changed.sum() == 2 and np.all(changed[:, a] == changed.any(axis=1))
    np.testing.assert_allclose(controller.q.weights[changed], 1.0 + 0.25 * delta)
    assert checkpoint.info == {"return": -1.0 - a, "steps": 1.0, "epsilon": 0.0}


# --- actions, ranges, settings ------------------------------------------------------------


def test_action_sets() -> None:
    np.testing.assert_array_equal(action_set(spaces.Discrete(5), (-1.0,)), np.arange(5))
    joint = action_set(spaces.MultiDiscrete([2, 2, 2]), (-1.0,))
    assert joint.shape == (8, 3)
    assert {tuple(row) for row in joint} == {
        (i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)
    }
    box = action_set(spaces.Box(-1.0, 1.0, shape=(1,)), (-1.0, 0.0, 1.0))
    np.testing.assert_array_equal(box, [[-1.0], [0.0], [1.0]])
    with pytest.raises(ValueError, match="box_actions"):
        action_set(spaces.Box(-1.0, 1.0, shape=(1,)), (-2.0, 2.0))


@pytest.mark.parametrize("env_id", SINGLE_AGENT_ENV_IDS)
def test_every_domain_runs_and_the_greedy_controller_is_vectorised(env_id: str, rng) -> None:
    core = make_core(env_id, max_steps=30)
    low, high = core.observation_box()
    assert low.shape == high.shape == core.observation_space.shape
    assert np.all(low < high) and np.all(np.isfinite(high))
    problem = PolicySearchProblem(core, policy_for(core), episodes=2)
    checkpoints = list(q_cmac(problem, QCMACSettings(), rng))
    assert [c.episodes for c in checkpoints] == [1, 2]
    obs = core.observe(core.reset(16, rng))
    actions = checkpoints[-1].controller(obs, rng)
    core.validate_action(actions, 16)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n_tiles": 0}, "n_tiles"),
        ({"n_tiles": 2.5}, "n_tiles"),
        ({"epsilon": 0.1, "epsilon_min": 0.2}, "epsilon_min"),
        ({"n_tilings": 0}, "n_tilings"),
        ({"learning_rate": -0.1}, "learning_rate"),
        ({"discount": 1.5}, "discount"),
        ({"epsilon": 1.5}, "epsilon"),
        ({"epsilon_decay": 0.0}, "epsilon_decay"),
        ({"epsilon_min": -0.1}, "epsilon_min"),
        ({"memory_size": 0}, "memory_size"),
        ({"initial_value": float("nan")}, "initial_value"),
        ({"box_actions": ()}, "box_actions"),
        ({"low": (0.0,)}, "low and high"),
        ({"offsets": "diagonal"}, "offsets"),
    ],
)
def test_bad_settings_name_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        QCMACSettings(**kwargs)


def test_wrong_range_length_is_rejected(rng) -> None:
    core = MountainCarCore()
    problem = PolicySearchProblem(core, policy_for(core), episodes=1)
    with pytest.raises(ValueError, match="2 entries"):
        next(q_cmac(problem, QCMACSettings(low=(0.0,), high=(1.0,)), rng))


# --- learning -----------------------------------------------------------------------------


def test_mountain_car_solved_within_100_episodes() -> None:
    core = MountainCarCore()
    problem = PolicySearchProblem(core, policy_for(core), episodes=100)
    checkpoints = list(q_cmac(problem, QCMACSettings(), np.random.default_rng(0)))
    assert [c.episodes for c in checkpoints] == list(range(1, 101))
    # The first episode, from optimistic values and no knowledge, hits the 400-step cap.
    assert checkpoints[0].info["steps"] == 400
    controller = checkpoints[-1].controller

    def act(rows: Any, obs: np.ndarray, rng: np.random.Generator) -> Any:
        a = controller(obs, rng)
        return a, a, np.zeros(len(rows))

    greedy = simulate(core, act, 100, np.random.default_rng(7))
    # Measured: every one of 100 greedy episodes reaches the goal, in 140 steps on average
    # (122-150 over seeds 0-9, longest single episode 213).
    assert greedy.terminated.all()
    assert greedy.lengths.mean() < 200


def test_deterministic_for_a_seed() -> None:
    core = MountainCarCore()
    problem = PolicySearchProblem(core, policy_for(core), episodes=5)

    def run() -> list[float]:
        return [
            c.info["return"] for c in q_cmac(problem, QCMACSettings(), np.random.default_rng(3))
        ]

    assert run() == run()
