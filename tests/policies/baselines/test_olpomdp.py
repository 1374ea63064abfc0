"""OLPOMDP: the trace and update by hand, bookkeeping, and learning on the planar arm."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import pytest
from gymnasium import spaces

from bayesrl.envs import CartPoleCore, PlanarArmCore
from bayesrl.envs.core import BatchedCore, StepResult
from bayesrl.envs.rollout import evaluate
from bayesrl.models.policy import (
    LinearGaussianPolicy,
    SoftmaxPolicy,
    parametric_controller,
    policy_for,
)
from bayesrl.policies.baselines.olpomdp import (
    OLPOMDPSettings,
    olpomdp,
    olpomdp_episode,
)
from bayesrl.policies.learners import PolicySearchProblem


class _LoggingCore(BatchedCore):
    """x starts at 0.5 and moves by the action (a − ½ if discrete); r = 1 + a. Logs actions."""

    observation_names: ClassVar[tuple[str, ...]] = ("x",)

    def __init__(self, discrete: bool) -> None:
        self.discrete = discrete
        self.max_steps = 100
        self.n_features = 2
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float64)
        self.action_space: spaces.Space[Any] = (
            spaces.Discrete(2) if discrete else spaces.Box(-np.inf, np.inf, shape=(1,))
        )
        self.log: list[float] = []

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.full((n, 1), 0.5)

    def step(self, state: np.ndarray, action: Any, rng: np.random.Generator) -> StepResult:
        a = np.asarray(action, dtype=np.float64).reshape(len(state))
        self.log.append(float(a[0]))
        move = a - 0.5 if self.discrete else a
        return StepResult(state + move[:, None], 1.0 + a, np.zeros(len(state), dtype=bool))

    def observe(self, state: np.ndarray) -> np.ndarray:
        return state

    def features(self, obs: np.ndarray) -> np.ndarray:
        return np.concatenate([np.ones_like(obs), obs], axis=-1)  # φ(s) = (1, x)

    def terminal(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros(obs.shape[:-1], dtype=bool)


def _softmax_grad(theta: np.ndarray, phi: np.ndarray, a: int) -> np.ndarray:
    w = theta.reshape(2, 2)
    logits = w @ phi
    p = np.exp(logits) / np.exp(logits).sum()
    return np.outer(np.eye(2)[a] - p, phi).ravel()


def _gaussian_grad(theta: np.ndarray, phi: np.ndarray, a: float, sigma: float) -> np.ndarray:
    return (a - theta @ phi) * phi / sigma**2


# α = 5 drives θ into the walls of the box [−1, 1]^d; the small α keep it inside.
@pytest.mark.parametrize(
    ("discrete", "alpha"), [(True, 0.3), (True, 5.0), (False, 0.02), (False, 5.0)]
)
def test_two_steps_by_hand(discrete: bool, alpha: float, rng) -> None:
    core = _LoggingCore(discrete)
    sigma = 0.5
    policy = (
        SoftmaxPolicy(n_features=2, n_actions=2)
        if discrete
        else LinearGaussianPolicy(n_features=2, noise_std=sigma)
    )
    beta, gamma = 0.8, 0.9
    settings = OLPOMDPSettings(step_size=alpha, trace_decay=beta)
    theta0 = np.zeros(policy.dim) if discrete else np.array([0.1, -0.2])
    result = olpomdp_episode(core, policy, theta0, settings, rng, max_steps=2, gamma=gamma)
    a0, a1 = core.log
    grad = (
        (lambda t, p, a: _softmax_grad(t, p, int(a)))
        if discrete
        else (lambda t, p, a: _gaussian_grad(t, p, a, sigma))
    )

    phi0 = np.array([1.0, 0.5])
    z1 = grad(theta0, phi0, a0)
    theta1 = np.clip(theta0 + alpha * (1.0 + a0) * z1, -1, 1)
    x1 = 0.5 + (a0 - 0.5 if discrete else a0)
    phi1 = np.array([1.0, x1])
    z2 = beta * z1 + grad(theta1, phi1, a1)
    theta2 = np.clip(theta1 + alpha * gamma * (1.0 + a1) * z2, -1, 1)

    np.testing.assert_allclose(result.theta, theta2, rtol=1e-12, atol=1e-12)
    assert result.ret == pytest.approx((1.0 + a0) + gamma * (1.0 + a1))
    assert result.steps == 2
    if alpha == 5.0:
        assert np.any(np.abs(result.theta) == 1.0)
    else:
        assert np.all(np.abs(result.theta) < 1.0) and not np.allclose(result.theta, theta0)


def test_trace_resets_each_episode(rng) -> None:
    core = _LoggingCore(discrete=True)
    policy = SoftmaxPolicy(n_features=2, n_actions=2)
    settings = OLPOMDPSettings(step_size=0.3, trace_decay=0.8)
    problem = PolicySearchProblem(core, policy, episodes=2, horizon=1)
    checkpoints = list(olpomdp(problem, settings, np.random.default_rng(5)))
    # Replaying two independent one-step episodes from the same stream gives the same θ:
    # nothing of episode 1's trace may leak into episode 2.
    replay_core, replay_rng = _LoggingCore(discrete=True), np.random.default_rng(5)
    theta = np.zeros(policy.dim)
    for _ in range(2):
        theta = olpomdp_episode(replay_core, policy, theta, settings, replay_rng, 1).theta
    z = _softmax_grad(np.zeros(4), np.array([1.0, 0.5]), int(core.log[0]))
    theta1 = 0.3 * (1.0 + core.log[0]) * z
    z = _softmax_grad(theta1, np.array([1.0, 0.5]), int(core.log[1]))
    np.testing.assert_allclose(theta, theta1 + 0.3 * (1.0 + core.log[1]) * z, atol=1e-12)
    assert core.log == replay_core.log
    assert [c.info["return"] for c in checkpoints] == [1.0 + a for a in core.log]


def test_checkpoint_bookkeeping_and_determinism() -> None:
    core = CartPoleCore(max_steps=200)
    problem = PolicySearchProblem(core, policy_for(core), episodes=12)

    def run() -> list[Any]:
        return list(olpomdp(problem, OLPOMDPSettings(step_size=0.01), np.random.default_rng(9)))

    checkpoints = run()
    assert [c.episodes for c in checkpoints] == list(range(1, 13))
    assert checkpoints[-1].episodes == problem.episodes
    assert all(c.info is not None and 1 <= c.info["steps"] <= 200 for c in checkpoints)
    assert [c.info["return"] for c in checkpoints] == [c.info["return"] for c in run()]
    obs = core.observe(core.reset(8, np.random.default_rng(0)))
    core.validate_action(checkpoints[-1].controller(obs, np.random.default_rng(0)), 8)


def test_improves_on_the_planar_arm() -> None:
    core = PlanarArmCore()
    policy = policy_for(core)
    problem = PolicySearchProblem(core, policy, episodes=100)
    start = parametric_controller(policy, np.zeros(policy.dim), core)
    before = evaluate(core, start, 100, np.random.default_rng(1))
    after = []
    for seed in range(4):
        *_, last = olpomdp(problem, OLPOMDPSettings(), np.random.default_rng(seed))
        after.append(evaluate(core, last.controller, 100, np.random.default_rng(1)))
    # Measured: θ = 0 (uniformly random torques) returns -559; after 100 episodes seeds 0-3
    # return -90, -177, -157, -156 (mean -145). With the gradient's sign flipped they return
    # -288, -114, -518, -689 (mean -402): all rewards are negative, so reinforcing whatever
    # was done still finds a lucky reach now and then, and a single seed would not tell.
    assert before < -500
    assert min(after) > -250
    assert np.mean(after) > -200


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"step_size": -0.1}, "step_size"),
        ({"step_size": 0.0}, "step_size"),
        ({"trace_decay": 1.0}, "trace_decay"),
        ({"trace_decay": -0.5}, "trace_decay"),
    ],
)
def test_bad_settings_name_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        OLPOMDPSettings(**kwargs)


def test_policy_must_fit_the_core(rng) -> None:
    problem = PolicySearchProblem(PlanarArmCore(), SoftmaxPolicy(n_features=3, n_actions=2), 1)
    with pytest.raises(ValueError, match="n_features"):
        next(olpomdp(problem, OLPOMDPSettings(), rng))
