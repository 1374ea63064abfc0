"""What a Gymnasium user expects of every environment: frames, vector envs, the fast single step.

Rendering (``rgb_array`` and ``human``), ``RecordVideo``, ``gymnasium.make_vec`` returning a
native vector env with ``NEXT_STEP`` autoreset, the single-system step giving the batched
core's numbers bit for bit, actions in the user's shapes and the warning on stepping past the
end of an episode.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence

from bayesrl.envs import CoreVectorEnv, make_core
from tests.conftest import ENV_IDS

#: The chapter-6 and other non-default variants, so every single-system branch is checked.
VARIANTS = [(env_id, {}) for env_id in ENV_IDS] + [
    ("bayesrl/CartPole-v0", {"action_mode": "discrete", "reward_mode": "penalty"}),
    ("bayesrl/Acrobot-v0", {"reward_mode": "handstand"}),
    ("bayesrl/Bicycle-v0", {"reward_mode": "lean", "init_noise": 0.5}),
    ("bayesrl/ColoredMaze-v0", {"size": 4, "sigma": 0.0}),
    ("bayesrl/PlanarArm-v0", {"kinematics": "linear", "reward_mode": "squared-distance"}),
]


def _variant_id(variant: tuple[str, dict]) -> str:
    env_id, kwargs = variant
    return env_id.split("/")[1] + "".join(f"-{k}={v}" for k, v in kwargs.items())


def _controller_actions(core, obs: np.ndarray, rng: np.random.Generator, explore: float):
    """The reference controller's action, or a random one with probability ``explore``."""
    if rng.random() < explore:
        return core.action_space.sample()
    action = core.reference_controller()(obs[None], rng)[0]
    return int(action) if np.ndim(action) == 0 else np.asarray(action)


# ----------------------------------------------------------------------------- single step


@pytest.mark.parametrize("variant", VARIANTS, ids=_variant_id)
def test_single_env_step_is_bit_identical_to_the_batched_core(variant) -> None:
    """``env.step`` (the scalar single-system path) against ``core.step`` on a batch of one:
    the same observations, rewards, flags and info, bit for bit, over whole episodes of the
    reference controller mixed with random actions (so goals, failures and the clipping
    branches all occur)."""
    env_id, kwargs = variant
    env = gym.make(env_id, **kwargs).unwrapped
    core = make_core(env_id, **kwargs)
    core.action_space.seed(1)
    pick = np.random.default_rng(1)
    obs, info = env.reset(seed=7)
    rng = np.random.default_rng(7)
    state = core.reset(1, rng)
    ends, steps = 0, 0
    for _ in range(600):
        action = _controller_actions(core, obs, pick, explore=0.3)
        obs, reward, terminated, truncated, info = env.step(action)
        result = core.step(state, core.validate_action(np.asarray(action)[None], 1), rng)
        state = result.state
        steps += 1
        assert obs.dtype == np.float64
        np.testing.assert_array_equal(obs, core.observe(state)[0])
        np.testing.assert_array_equal(env.state, state[0])
        assert reward == result.reward[0] and type(reward) is float
        assert terminated == bool(result.terminated[0]) and type(terminated) is bool
        for key, value in core.info(state).items():
            np.testing.assert_array_equal(info[key], value[0])
        if terminated or truncated or steps == 150:
            ends += 1
            steps = 0
            obs, info = env.reset()
            state = core.reset(1, rng)
            np.testing.assert_array_equal(obs, core.observe(state)[0])
    assert ends >= 3


def test_continuous_cartpole_takes_a_scalar_or_a_shape_1_action() -> None:
    """``step(0.5)``, ``step([0.5])`` and ``step(np.float32(0.5))`` are the same action (issue
    14); a batched ``(1, 1)`` is refused in the user's own terms."""
    results = []
    for action in (0.5, [0.5], np.array([0.5]), np.float32(0.5), np.array(0.5)):
        env = gym.make("bayesrl/CartPole-v0")
        env.reset(seed=0)
        results.append(env.step(action)[:2])
    assert all(np.array_equal(r[0], results[0][0]) and r[1] == results[0][1] for r in results)
    env = gym.make("bayesrl/CartPole-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"a scalar or an array of shape \(1,\)") as error:
        env.step(np.array([[0.5]]))
    assert "expected shape (1, 1)" not in str(error.value)
    with pytest.raises(ValueError, match="out of range"):
        env.step(float("nan"))


def test_stepping_past_termination_warns_once_per_episode() -> None:
    """As Gymnasium's classic-control envs: a warning on the first step after ``terminated``;
    none past ``truncated`` (a time limit, after which the dynamics stay defined)."""
    env = gym.make("bayesrl/MountainCar-v0", max_steps=2, goal_position=0.45).unwrapped
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.step(1)
        assert env.step(1)[3]  # truncated
        env.step(1)  # silent past truncation
        env.state = np.array([0.44, 0.02])
        assert env.step(1)[2]  # terminated
    with pytest.warns(UserWarning, match="already returned terminated = True"):
        env.step(1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.step(1)  # once per episode
        env.reset()
        env.step(1)


# ----------------------------------------------------------------------------- rendering


def _distinct_colours(frame: np.ndarray) -> int:
    return len(np.unique(frame.reshape(-1, 3), axis=0))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_env_renders_a_frame_that_follows_the_state(env_id: str, tmp_path: Path) -> None:
    """A saved frame of each environment: RGB uint8 of the domain's size, not blank (several
    distinct colours), and a different picture once the system has moved."""
    import pygame

    env = gym.make(env_id, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    first = env.render()
    core = env.unwrapped.core
    pick = np.random.default_rng(0)
    core.action_space.seed(0)
    for _ in range(15):
        obs, _, terminated, truncated, _ = env.step(_controller_actions(core, obs, pick, 0.2))
        if terminated or truncated:
            break
    later = env.render()
    for frame in (first, later):
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
        assert min(frame.shape[:2]) >= 100
        assert _distinct_colours(frame) >= 4
    assert first.shape == later.shape
    assert not np.array_equal(first, later)
    path = tmp_path / f"{env_id.split('/')[1]}.png"
    pygame.image.save(pygame.surfarray.make_surface(later.swapaxes(0, 1)), str(path))
    loaded = pygame.surfarray.array3d(pygame.image.load(str(path))).swapaxes(0, 1)
    np.testing.assert_array_equal(loaded, later)
    env.close()


def test_the_maze_frame_draws_the_agents_path() -> None:
    """Cells the agent walked through carry the path's black line; an unvisited cell does not."""
    env = gym.make("bayesrl/ColoredMaze-v0", size=5, render_mode="rgb_array")
    env.reset(seed=0)
    before = env.render()
    for action in (1, 1, 3, 3):  # down, down, right, right
        env.step(action)
    after = env.render()
    cell = after.shape[0] // 5

    def black(frame: np.ndarray, row: int, col: int) -> int:
        block = frame[row * cell : (row + 1) * cell, col * cell : (col + 1) * cell]
        return int(np.all(block == 0, axis=-1).sum())

    assert black(after, 1, 0) > black(before, 1, 0)  # walked through
    assert black(after, 2, 1) > black(before, 2, 1)
    assert black(after, 4, 4) == black(before, 4, 4) == 0  # the goal, far away


def test_human_mode_shows_the_rgb_frame_in_a_window(monkeypatch: pytest.MonkeyPatch) -> None:
    """``render_mode="human"`` draws each step's frame into the pygame display (SDL's dummy
    video driver stands in for a screen)."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    import pygame

    env = gym.make("bayesrl/Acrobot-v0", render_mode="human")
    env.reset(seed=0)
    for _ in range(3):
        env.step(2)
    shown = pygame.surfarray.array3d(pygame.display.get_surface()).swapaxes(0, 1)
    core = env.unwrapped.core
    np.testing.assert_array_equal(shown, core.frame(env.unwrapped.state))
    assert env.render() is None
    env.close()


def test_record_video_writes_a_video(tmp_path: Path) -> None:
    pytest.importorskip("moviepy")
    folder = tmp_path / "videos"
    env = gym.wrappers.RecordVideo(
        gym.make("bayesrl/CartPole-v0", render_mode="rgb_array"),
        str(folder),
        episode_trigger=lambda episode: True,
        disable_logger=True,
    )
    obs, _ = env.reset(seed=0)
    for _ in range(25):
        action = env.unwrapped.core.reference_controller()(obs[None], None)[0]
        obs, _, terminated, truncated, _ = env.step(action)
        assert not (terminated or truncated)
    env.close()
    videos = list(folder.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_render_collection_gathers_one_frame_per_step() -> None:
    env = gym.wrappers.RenderCollection(gym.make("bayesrl/PlanarArm-v0", render_mode="rgb_array"))
    env.reset(seed=0)
    for _ in range(4):
        env.step(np.array([1, 0, 1]))
    frames = env.render()
    assert len(frames) == 5
    assert len({f.tobytes() for f in frames}) == 5


# ----------------------------------------------------------------------------- vector envs


def _next_step_reference(core, seed: int, actions: list[np.ndarray]):
    """NEXT_STEP autoreset written out on the batched core: what the vector env must return."""
    rng = np.random.default_rng(seed)
    n = len(actions[0])
    state = core.reset(n, rng)
    t = np.zeros(n, dtype=int)
    due = np.zeros(n, dtype=bool)
    out = [(core.observe(state).copy(),)]
    for action in actions:
        result = core.step(state, action, rng)
        state, reward, terminated = result.state, result.reward.copy(), result.terminated.copy()
        t += 1
        if due.any():
            state[due] = core.reset(int(due.sum()), rng)
            t[due] = 0
            reward[due] = 0.0
            terminated[due] = False
        truncated = ~terminated & ~due & (t >= core.max_steps)
        due = terminated | truncated
        out.append((core.observe(state).copy(), reward, terminated, truncated))
    return out


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_make_vec_is_a_native_vector_env_equal_to_the_batched_core(env_id: str) -> None:
    """``gym.make_vec`` gives a :class:`CoreVectorEnv` whose steps are the batched core's,
    with NEXT_STEP autoreset (short episodes so terminations, truncations and resets all
    occur), and whose outputs lie in its batched spaces."""
    n, seed, max_steps = 4, 3, 6
    envs = gym.make_vec(env_id, num_envs=n, max_steps=max_steps)
    assert isinstance(envs, CoreVectorEnv)
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    assert envs.observation_space.shape == (n, *envs.single_observation_space.shape)
    envs.action_space.seed(seed)
    actions = [envs.action_space.sample() for _ in range(20)]
    expected = _next_step_reference(make_core(env_id, max_steps=max_steps), seed, actions)
    obs, info = envs.reset(seed=seed)
    np.testing.assert_array_equal(obs, expected[0][0])
    resets = 0
    for action, (exp_obs, exp_reward, exp_term, exp_trunc) in zip(
        actions, expected[1:], strict=True
    ):
        obs, reward, terminated, truncated, info = envs.step(action)
        assert obs in envs.observation_space
        np.testing.assert_array_equal(obs, exp_obs)
        np.testing.assert_array_equal(reward, exp_reward)
        np.testing.assert_array_equal(terminated, exp_term)
        np.testing.assert_array_equal(truncated, exp_trunc)
        for key in info:
            if not key.startswith("_"):
                assert info[key].shape[0] == n and info[f"_{key}"].all()
        resets += int((terminated | truncated).sum())
    assert resets >= n  # every sub-env ended at least once
    envs.close()


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        ("bayesrl/ColoredMaze-v0", {"size": 3, "sigma": 0.0, "max_steps": 5}),
        ("bayesrl/Bicycle-v0", {"displacement_noise": 0.0, "max_steps": 40}),
    ],
)
def test_native_vector_env_matches_gymnasiums_sync_vector_env(env_id: str, kwargs: dict) -> None:
    """On deterministic variants (no noise, fixed start) the native vector env and
    Gymnasium's own ``SyncVectorEnv`` over ``gym.make`` agree step for step: the same
    autoreset, observations, rewards, flags."""
    native = gym.make_vec(env_id, num_envs=3, **kwargs)
    sync = gym.make_vec(env_id, num_envs=3, vectorization_mode="sync", **kwargs)
    assert isinstance(sync, gym.vector.SyncVectorEnv)
    assert data_equivalence(native.reset(seed=0)[0], sync.reset(seed=0)[0])
    native.action_space.seed(0)
    ends = 0
    for _ in range(60):
        action = native.action_space.sample()
        ours, theirs = native.step(action), sync.step(action)
        for a, b in zip(ours[:4], theirs[:4], strict=True):
            np.testing.assert_array_equal(a, b)
        ends += int((ours[2] | ours[3]).sum())
    assert ends >= 3


def test_vector_env_renders_one_frame_per_sub_env() -> None:
    envs = gym.make_vec("bayesrl/MountainCar-v0", num_envs=3, render_mode="rgb_array")
    envs.reset(seed=0)
    envs.step(np.array([0, 1, 1]))
    frames = envs.render()
    assert len(frames) == 3
    assert all(f.shape == (400, 600, 3) and f.dtype == np.uint8 for f in frames)
    assert len({f.tobytes() for f in frames}) == 3  # three different start positions


def test_vector_env_refuses_bad_arguments() -> None:
    with pytest.raises(ValueError, match="num_envs must be a positive integer, got 0"):
        gym.make_vec("bayesrl/CartPole-v0", num_envs=0)
    with pytest.raises(ValueError, match="render_mode"):
        gym.make_vec("bayesrl/CartPole-v0", num_envs=2, render_mode="human")
    envs = gym.make_vec("bayesrl/CartPole-v0", num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        envs.step(np.zeros((2, 1)))
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 1\)"):
        envs.step(np.zeros(3))
    assert math.isfinite(envs.step(np.zeros((2, 1)))[1].sum())
