"""Every registered environment: Gymnasium's checker, determinism, core/wrapper agreement."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from bayesrl.envs import ENVIRONMENTS, make_core
from tests.conftest import ENV_IDS


def _random_actions(env: gym.Env, n: int, seed: int) -> list:
    env.action_space.seed(seed)
    return [env.action_space.sample() for _ in range(n)]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_check_env(env_id: str) -> None:
    check_env(gym.make(env_id, render_mode="rgb_array").unwrapped)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_trajectory(env_id: str) -> None:
    def run(seed: int) -> list[np.ndarray]:
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for a in _random_actions(env, 60, seed):
            obs, reward, terminated, truncated, _ = env.step(a)
            out.append(np.append(obs, reward))
            if terminated or truncated:
                obs, _ = env.reset()
        return out

    first, second, other = run(3), run(3), run(4)
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))
    assert not all(np.array_equal(a, b) for a, b in zip(first, other, strict=True))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_wrapper_equals_batch_of_one_core(env_id: str) -> None:
    """Same seed: the Gymnasium env and the core driven by default_rng(seed) agree exactly."""
    env = gym.make(env_id).unwrapped
    core = make_core(env_id)
    seed = 11
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    state = core.reset(1, rng)
    np.testing.assert_array_equal(obs, core.observe(state)[0])
    for a in _random_actions(env, 200, seed):
        obs, reward, terminated, _, _ = env.step(a)
        result = core.step(state, core.validate_action(np.asarray(a)[None], 1), rng)
        state = result.state
        np.testing.assert_array_equal(obs, core.observe(state)[0])
        assert reward == result.reward[0]
        assert terminated == result.terminated[0]
        if terminated:
            break


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_batch_rows_are_independent_systems(env_id: str) -> None:
    """Stepping a batch equals stepping each row alone (noise-free dynamics)."""
    noise_free = {
        "bayesrl/Bicycle-v0": {"displacement_noise": 0.0},
        "bayesrl/ColoredMaze-v0": {"sigma": 0.0},
    }
    kwargs = noise_free.get(env_id, {})
    core = make_core(env_id, **kwargs)
    rng = np.random.default_rng(5)
    state = core.reset(6, rng)
    space = core.action_space
    space.seed(5)
    for _ in range(30):
        action = np.stack([np.asarray(space.sample()) for _ in range(len(state))])
        batched = core.step(state, action, rng)
        for i in range(len(state)):
            single = core.step(state[i : i + 1], action[i : i + 1], rng)
            np.testing.assert_array_equal(single.state[0], batched.state[i])
            assert single.reward[0] == batched.reward[i]
        state = batched.state


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_terminal_predicate_agrees_with_step(env_id: str) -> None:
    """``core.terminal`` on the next observation is exactly ``step``'s termination.

    Half the systems act at random (they fail), half with the reference controller (it
    reaches the goals), so both kinds of terminal state occur.
    """
    core = make_core(env_id)
    controller = core.reference_controller()
    rng = np.random.default_rng(2)
    state = core.reset(64, rng)
    core.action_space.seed(2)
    seen = 0
    for _ in range(400):
        action = controller(core.observe(state), rng)
        random_rows = np.arange(len(state)) % 2 == 0
        action[random_rows] = np.stack([np.asarray(core.action_space.sample()) for _ in range(32)])
        result = core.step(state, action, rng)
        np.testing.assert_array_equal(core.terminal(core.observe(result.state)), result.terminated)
        seen += int(result.terminated.sum())
        state = np.where(result.terminated[:, None], core.reset(len(state), rng), result.state)
    assert seen > 0


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_features_are_vectorised(env_id: str, rng: np.random.Generator) -> None:
    core = make_core(env_id)
    obs = core.observe(core.reset(12, rng))
    phi = core.features(obs)
    assert phi.shape == (12, core.n_features)
    stacked = core.features(obs.reshape(3, 4, -1))
    np.testing.assert_array_equal(stacked.reshape(12, -1), phi)
    np.testing.assert_array_equal(core.features(obs[:1])[0], phi[0])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_truncates_at_max_steps(env_id: str) -> None:
    env = gym.make(env_id, max_steps=5).unwrapped
    env.reset(seed=0)
    flags = []
    noop = {"bayesrl/Bicycle-v0": 4, "bayesrl/Acrobot-v0": 1}.get(env_id)
    for _ in range(5):
        a = env.action_space.sample() if noop is None else noop
        _, _, terminated, truncated, _ = env.step(a)
        flags.append((terminated, truncated))
    assert flags[-1] == (False, True)
    assert all(f == (False, False) for f in flags[:-1])


BAD_ARGUMENTS = [
    ("bayesrl/MountainCar-v0", {"max_steps": -1}, "max_steps"),
    ("bayesrl/MountainCar-v0", {"goal_position": 2.0}, "goal_position"),
    ("bayesrl/Acrobot-v0", {"reward_mode": "height"}, "reward_mode"),
    ("bayesrl/Acrobot-v0", {"max_steps": 0}, "max_steps"),
    ("bayesrl/CartPole-v0", {"action_mode": "analog"}, "action_mode"),
    ("bayesrl/CartPole-v0", {"force_bound": -5.0}, "force_bound"),
    ("bayesrl/CartPole-v0", {"reward_mode": "survival"}, "reward_mode"),
    ("bayesrl/PlanarArm-v0", {"target": (5.0, 0.0)}, "target"),
    ("bayesrl/PlanarArm-v0", {"damping": 1.5}, "damping"),
    ("bayesrl/PlanarArm-v0", {"max_steps": 2.5}, "max_steps"),
    ("bayesrl/PlanarArm-v0", {"kinematics": "bent"}, "kinematics"),
    ("bayesrl/PlanarArm-v0", {"reward_mode": "cubed"}, "reward_mode"),
    ("bayesrl/Bicycle-v0", {"reward_mode": "distance"}, "reward_mode"),
    ("bayesrl/Bicycle-v0", {"torque_scale": 0.0}, "torque_scale"),
    ("bayesrl/Bicycle-v0", {"n_features": 16}, "n_features"),
]


@pytest.mark.parametrize(("env_id", "kwargs", "name"), BAD_ARGUMENTS)
def test_bad_constructor_arguments(env_id: str, kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        ENVIRONMENTS[env_id][0](**kwargs)


BAD_ACTIONS = [
    ("bayesrl/MountainCar-v0", 2, "out of range"),
    ("bayesrl/MountainCar-v0", -1, "out of range"),
    ("bayesrl/MountainCar-v0", 0.5, "integers"),
    ("bayesrl/MountainCar-v0", [0, 1], "shape"),
    ("bayesrl/Acrobot-v0", 3, "out of range"),
    ("bayesrl/CartPole-v0", np.array([6.0]), "out of range"),
    ("bayesrl/CartPole-v0", np.array([np.nan]), "out of range"),
    ("bayesrl/CartPole-v0", np.array([[1.0]]), r"a scalar or an array of shape \(1,\)"),
    ("bayesrl/CartPole-v0", 1.5, "out of range"),
    ("bayesrl/PlanarArm-v0", np.array([0, 1]), "shape"),
    ("bayesrl/PlanarArm-v0", np.array([0, 1, 2]), "out of range"),
    ("bayesrl/Bicycle-v0", 5, "out of range"),
]


@pytest.mark.parametrize(("env_id", "action", "message"), BAD_ACTIONS)
def test_bad_actions(env_id: str, action, message: str) -> None:
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_unknown_environment_id() -> None:
    with pytest.raises(ValueError, match="unknown environment 'bayesrl/Maze-v0'"):
        make_core("bayesrl/Maze-v0")


def test_step_before_reset() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        gym.make("bayesrl/MountainCar-v0").unwrapped.step(0)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_each_core_carries_its_domain_knowledge(env_id: str) -> None:
    """The boxes, the reference controller and (ch. 6 domains) the query starts live on the
    core and fit its own spaces: what the baselines, the demo and the preference learners
    read from it instead of tables of their own."""
    core = make_core(env_id)
    rng = np.random.default_rng(4)
    obs = core.observe(core.reset(32, rng))
    for low, high in (core.observation_box(), core.typical_box()):
        assert low.shape == high.shape == core.observation_space.shape
        assert np.all(np.isfinite(low)) and np.all(low < high)
    low, high = core.observation_box()
    assert np.all((obs >= low) & (obs <= high))  # start observations lie inside the box
    actions = core.reference_controller()(obs, rng)
    core.validate_action(actions, 32)
    if core.preference_task is None:
        with pytest.raises(ValueError, match="start states"):
            core.query_starts(2, rng)
        return
    task_core = make_core(env_id, **core.preference_task.kwargs)
    starts = task_core.query_starts(16, rng)
    assert starts.shape == task_core.reset(16, rng).shape
    result = task_core.step(
        starts, task_core.reference_controller()(task_core.observe(starts), rng), rng
    )
    assert np.all(np.isfinite(result.state))
    assert task_core.kernel_actions is not None
    assert len(task_core.kernel_actions) == task_core.action_space.n


def test_hand_model_features_exist_only_where_a_domain_defines_them() -> None:
    have = {env_id for env_id in ENV_IDS if make_core(env_id).hand_model_features() is not None}
    assert have == {"bayesrl/MountainCar-v0"}
    features = make_core("bayesrl/MountainCar-v0").hand_model_features()
    assert features(np.array([[-0.5, 0.01]]), np.array([1])).shape == (1, 5)
