"""The PPO baseline: it learns, its episode bookkeeping, determinism, settings, the extra."""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch

from bayesrl.envs import make_core
from bayesrl.envs.rollout import evaluate
from bayesrl.models.policy import policy_for
from bayesrl.policies.baselines.ppo import PPOSettings, ppo
from bayesrl.policies.learners import Checkpoint, PolicySearchProblem
from tests.conftest import ENV_IDS


def problem_on(
    env_id: str, episodes: int, horizon: int, **core_kwargs: object
) -> PolicySearchProblem:
    core = make_core(env_id, **core_kwargs)
    return PolicySearchProblem(core, policy_for(core), episodes=episodes, horizon=horizon)


def arm(episodes: int, horizon: int = 10, **core_kwargs: object) -> PolicySearchProblem:
    # The tip starts 2.8 from the target and, from rest, moves less than 1 in 10 steps: no
    # episode of <= 10 steps reaches the goal, so every episode lasts exactly the horizon.
    return problem_on("bayesrl/PlanarArm-v0", episodes, horizon, **core_kwargs)


def observations(problem: PolicySearchProblem, n: int = 500) -> np.ndarray:
    rng = np.random.default_rng(7)
    return rng.uniform(-1.0, 1.0, size=(n, problem.core.observation_space.shape[0]))


def actions(checkpoint: Checkpoint, obs: np.ndarray) -> np.ndarray:
    return checkpoint.controller(obs, np.random.default_rng(3))


def test_ppo_balances_the_cart_pole() -> None:
    # Measured at this seed: a uniformly random force scores 34.5 over 100 steps, PPO's
    # deterministic policy 46.0 after its first update (15 episodes) and 99.6 after 200
    # episodes (8 seeds: 97.7 to 99.7); the maximum is < 100 (1 per step less the angle and
    # position costs).
    problem = problem_on("bayesrl/CartPole-v0", episodes=200, horizon=100)
    core = problem.core

    def random_force(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(len(obs), 1))

    random_return = evaluate(core, random_force, 200, np.random.default_rng(1), 100)
    checkpoints = list(ppo(problem, PPOSettings(n_steps=512), np.random.default_rng(0)))
    first = evaluate(core, checkpoints[0].controller, 100, np.random.default_rng(2), 100)
    final = evaluate(core, checkpoints[-1].controller, 100, np.random.default_rng(2), 100)
    assert 30.0 < random_return < 38.0
    assert first < 60.0
    assert final > 95.0
    assert final > random_return + 55.0


def test_checkpoints_count_the_running_episode_and_stop_at_the_budget() -> None:
    # The untrained policy comes first, at 0 episodes. 10-step episodes, rollouts of 64
    # steps: after 64, 128 and 192 steps 7, 13 and 20 episodes have started. The 20th ends
    # at step 200, inside the 4th rollout, which is cut there and not learned from, so the
    # last policy is the third's.
    problem = arm(episodes=20)
    settings = PPOSettings(n_steps=64, batch_size=32, deterministic=False)
    checkpoints = list(ppo(problem, settings, np.random.default_rng(0)))
    assert [c.episodes for c in checkpoints] == [0, 7, 13, 20, 20]
    assert [c.info["timesteps"] for c in checkpoints if c.info] == [0.0, 64.0, 128.0, 192.0, 200.0]
    obs = observations(problem)
    np.testing.assert_array_equal(actions(checkpoints[-1], obs), actions(checkpoints[-2], obs))
    assert not np.array_equal(actions(checkpoints[2], obs), actions(checkpoints[3], obs))


def test_a_budget_met_on_a_rollouts_last_step_is_learned_from() -> None:
    # Rollouts of 50 steps, 10-step episodes: the 20th episode ends the 4th rollout, which
    # is still learned from. The core's own cap of 5 steps is overridden by the horizon of
    # 10, as in the roll-out engine.
    problem = arm(episodes=20, max_steps=5)
    settings = PPOSettings(n_steps=50, batch_size=25, deterministic=False)
    checkpoints = list(ppo(problem, settings, np.random.default_rng(0)))
    assert [c.episodes for c in checkpoints] == [0, 5, 10, 15, 20]
    assert [c.info["timesteps"] for c in checkpoints if c.info] == [0.0, 50.0, 100.0, 150.0, 200.0]
    obs = observations(problem)
    assert not np.array_equal(actions(checkpoints[-1], obs), actions(checkpoints[-2], obs))


def test_episodes_never_decrease_and_end_at_the_budget_with_variable_lengths() -> None:
    problem = problem_on("bayesrl/CartPole-v0", episodes=30, horizon=100)
    checkpoints = list(
        ppo(problem, PPOSettings(n_steps=128, batch_size=64), np.random.default_rng(5))
    )
    episodes = [c.episodes for c in checkpoints]
    assert episodes == sorted(episodes)
    assert episodes[-1] == problem.episodes
    assert len(checkpoints) > 3


def test_the_same_seed_gives_the_same_policies_whatever_the_caller_draws() -> None:
    problem = arm(episodes=20)
    settings = PPOSettings(n_steps=64, batch_size=32)
    obs = observations(problem)
    quiet = [actions(c, obs) for c in ppo(problem, settings, np.random.default_rng(11))]
    torch_state, numpy_state = torch.get_rng_state(), np.random.get_state()  # noqa: NPY002
    noisy = []
    for checkpoint in ppo(problem, settings, np.random.default_rng(11)):
        # The caller uses the global generators SB3 trains with between checkpoints.
        torch.rand(10)
        np.random.random(10)  # noqa: NPY002
        noisy.append(actions(checkpoint, obs))
    other = [actions(c, obs) for c in ppo(problem, settings, np.random.default_rng(12))]
    assert len(quiet) == len(noisy) == 5
    for a, b in zip(quiet, noisy, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(quiet[-1], other[-1])
    # Training left the caller's generators where the caller's own draws put them.
    torch.set_rng_state(torch_state)
    np.random.set_state(numpy_state)  # noqa: NPY002
    for _ in range(5):
        torch.rand(10)
        np.random.random(10)  # noqa: NPY002
    expected_torch, expected_numpy = torch.rand(3), np.random.random(3)  # noqa: NPY002
    torch.set_rng_state(torch_state)
    np.random.set_state(numpy_state)  # noqa: NPY002
    for _ in ppo(problem, settings, np.random.default_rng(11)):
        torch.rand(10)
        np.random.random(10)  # noqa: NPY002
    torch.testing.assert_close(torch.rand(3), expected_torch)
    np.testing.assert_array_equal(np.random.random(3), expected_numpy)  # noqa: NPY002


def test_sampled_actions_come_from_the_controllers_rng_and_threads_are_restored() -> None:
    problem = arm(episodes=7)
    settings = PPOSettings(n_steps=64, batch_size=32, deterministic=False, torch_threads=1)
    checkpoint = next(iter(ppo(problem, settings, np.random.default_rng(0))))
    obs = observations(problem)
    threads = torch.get_num_threads()
    a = checkpoint.controller(obs, np.random.default_rng(1))
    torch.rand(5)
    b = checkpoint.controller(obs, np.random.default_rng(1))
    c = checkpoint.controller(obs, np.random.default_rng(2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert torch.get_num_threads() == threads


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_controller_actions_are_valid_env_actions(env_id: str) -> None:
    problem = problem_on(env_id, episodes=2, horizon=5)
    for deterministic in (True, False):
        settings = PPOSettings(n_steps=8, batch_size=8, deterministic=deterministic)
        checkpoint = list(ppo(problem, settings, np.random.default_rng(0)))[-1]
        obs = problem.core.observe(problem.core.reset(6, np.random.default_rng(1)))
        a = checkpoint.controller(obs, np.random.default_rng(2))
        np.testing.assert_array_equal(problem.core.validate_action(a, 6), a)
        assert a.dtype == problem.core.action_space.dtype


def test_gamma_none_uses_the_problems_discount() -> None:
    core = make_core("bayesrl/PlanarArm-v0")
    problem = PolicySearchProblem(core, policy_for(core), episodes=10, horizon=10, gamma=0.5)
    obs = observations(problem, 2000)

    def sampled(gamma: float | None) -> list[np.ndarray]:
        settings = PPOSettings(n_steps=50, batch_size=25, gamma=gamma, deterministic=False)
        return [actions(c, obs) for c in ppo(problem, settings, np.random.default_rng(0))]

    inherited, half, default = sampled(None), sampled(0.5), sampled(0.99)
    for a, b in zip(inherited, half, strict=True):
        np.testing.assert_array_equal(a, b)
    # Measured: 77 of the 6000 sampled joint actions differ after training with 0.99.
    assert np.sum(default[-1] != half[-1]) > 10


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("n_steps", 0),
        ("batch_size", 0),
        ("batch_size", 4096),
        ("batch_size", 1),
        ("n_epochs", 0),
        ("learning_rate", 0.0),
        ("learning_rate", float("nan")),
        ("gamma", 1.5),
        ("gae_lambda", -0.1),
        ("clip_range", 0.0),
        ("clip_range_vf", -1.0),
        ("ent_coef", -0.01),
        ("vf_coef", -1.0),
        ("max_grad_norm", 0.0),
        ("target_kl", 0.0),
        ("net_arch", (64, 0)),
        ("net_arch", [64, 64]),
        ("torch_threads", 0),
    ],
)
def test_bad_settings_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        PPOSettings(**{field: value})


def test_batch_size_one_is_allowed_without_advantage_normalisation() -> None:
    assert PPOSettings(batch_size=1, normalize_advantage=False).batch_size == 1


def test_missing_stable_baselines3_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    with pytest.raises(ImportError, match=r"pip install bayesrl\[baselines\]"):
        ppo(arm(episodes=1), PPOSettings(), np.random.default_rng(0))
