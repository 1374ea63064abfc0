"""Learned linear domain models and model roll-outs for MBOA (thesis sec. 5.2.3, 5.3.1)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import pytest
from gymnasium import spaces
from numpy.testing import assert_allclose, assert_array_equal
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar
from scipy.stats import multivariate_normal

from bayesrl.envs import CartPoleCore, MountainCarCore
from bayesrl.envs.core import BatchedCore, StepResult
from bayesrl.envs.rollout import rollout
from bayesrl.inference.linear_dynamics import (
    fit_linear_dynamics,
    model_based_beta,
    model_returns,
    model_rollouts,
)
from bayesrl.models.linear_dynamics import (
    LinearDynamicsModel,
    LinearTransitionFeatures,
    ModelFeatures,
    QuadraticRewardFeatures,
    default_features,
)
from bayesrl.models.policy import LinearGaussianPolicy, SoftmaxPolicy
from bayesrl.utils import FloatArray

# x' = A x + B a + c with a linear-plus-diagonal-quadratic reward: exactly representable by
# the "poor" features [1, s, a, a ⊗ s] and the reward features [1, s', s'², a, a²].
A = np.array([[0.9, 0.1], [-0.2, 0.8]])
B = np.array([[0.0], [0.5]])
C = np.array([0.05, -0.02])
REWARD_WEIGHTS = np.array([1.0, 0.3, 0.0, -0.5, -0.2, 0.0, -0.1])
TRANSITION_WEIGHTS = np.vstack([C, A.T, B.T, np.zeros((2, 2))])


class LinearCore(BatchedCore):
    """A deterministic linear system; starts from ``starts`` (resampled uniformly) if given."""

    observation_names: ClassVar[tuple[str, ...]] = ("x1", "x2")

    def __init__(self, starts: FloatArray | None = None, threshold: float = 1.2) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)
        self.max_steps = 30
        self.n_features = 2
        self.starts = starts
        self.threshold = threshold

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        if self.starts is None:
            return rng.uniform(-1.0, 1.0, size=(n, 2))
        # The same draw as model_rollouts' P̂0, so both consume the stream identically.
        return self.starts[rng.integers(len(self.starts), size=n)]

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        nxt = state @ A.T + action @ B.T + C
        a = action[:, 0]
        psi = np.column_stack([np.ones(len(a)), nxt, nxt**2, a, a**2])
        return StepResult(nxt, psi @ REWARD_WEIGHTS, self.terminal(nxt))

    def observe(self, state: FloatArray) -> FloatArray:
        return state

    def features(self, obs: FloatArray) -> FloatArray:
        return obs

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        return np.asarray(obs[..., 0] > self.threshold)


GAUSSIAN = LinearGaussianPolicy(n_features=2, action_dim=1, noise_std=0.5, low=-1.0, high=1.0)
SOFTMAX = SoftmaxPolicy(n_features=8, n_actions=2)
# Push in the direction of the velocity (φ_1 = v / 0.07): the energy-pumping controller.
PUMP = np.zeros(16)
PUMP[[1, 9]] = [-50.0, 50.0]
# Mountain car: v' = v + 0.001 (2a − 1) − 0.0025 cos 3x, x' = x + v' on [1, x, v, 1[a=1], cos 3x].
HAND_WEIGHTS = np.array(
    [[-0.001, -0.001], [1.0, 0.0], [1.0, 1.0], [0.002, 0.002], [-0.0025, -0.0025]]
)


@pytest.fixture(scope="module")
def linear_data() -> tuple[LinearDynamicsModel, Any]:
    thetas = np.random.default_rng(1).uniform(-1.0, 1.0, size=(8, 2))
    data = rollout(LinearCore(), GAUSSIAN, thetas, 5, np.random.default_rng(2))
    return fit_linear_dynamics(data, LinearCore()), data


@pytest.fixture(scope="module")
def car_data() -> Any:
    thetas = np.random.default_rng(3).uniform(-1.0, 1.0, size=(4, 16))
    return rollout(MountainCarCore(), SOFTMAX, thetas, 1, np.random.default_rng(4))


def test_exact_linear_system_recovers_the_weights(linear_data: Any) -> None:
    model, data = linear_data
    assert data.mask.sum() > 500  # enough transitions to identify 6 + 7 weights
    assert_allclose(model.transition_weights, TRANSITION_WEIGHTS, atol=1e-8, rtol=0)
    assert_allclose(model.reward_weights, REWARD_WEIGHTS, atol=1e-8, rtol=0)
    assert_array_equal(model.start_observations, data.observations[:, 0])


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_exact_model_reproduces_the_real_returns(linear_data: Any, gamma: float) -> None:
    model, _ = linear_data
    core = LinearCore(starts=model.start_observations)
    thetas = np.array([[0.8, 0.3], [-0.9, 0.6], [0.1, -0.7], [1.0, 1.0]])
    real = rollout(core, GAUSSIAN, thetas, 64, np.random.default_rng(5))
    # Preconditions: the real episodes stay inside the model's clipping box, and some end at
    # the terminal set, so both the return and the stopping rule are compared.
    inside = (real.observations >= model.low) & (real.observations <= model.high)
    assert inside.all()
    assert 0 < real.terminated.sum() < real.n_episodes
    assert np.ptp(real.mean_returns(gamma)) > 1.0

    sim = model_rollouts(model, core, GAUSSIAN, thetas, 64, None, np.random.default_rng(5), gamma)
    assert_allclose(sim.mean_returns(), real.mean_returns(gamma), rtol=1e-10, atol=1e-10)
    assert_allclose(sim.returns.ravel(), real.returns(gamma), rtol=1e-10, atol=1e-10)
    assert_array_equal(sim.lengths.ravel(), real.lengths)
    assert_array_equal(sim.terminated.ravel(), real.terminated)
    m = model_returns(model, core, GAUSSIAN, thetas, 64, None, np.random.default_rng(5), gamma)
    assert_allclose(m, real.mean_returns(gamma), rtol=1e-10, atol=1e-10)


def test_ridge_matches_the_normal_equations(linear_data: Any) -> None:
    _, data = linear_data
    model = fit_linear_dynamics(data, LinearCore(), ridge=3.0)
    features = LinearTransitionFeatures(LinearCore().action_space)
    phi = features(data.observations[:, :-1][data.mask], np.clip(data.actions[data.mask], -1, 1))
    target = data.observations[:, 1:][data.mask]
    expected = np.linalg.solve(phi.T @ phi + 3.0 * np.eye(phi.shape[1]), phi.T @ target)
    assert_allclose(model.transition_weights, expected, rtol=1e-8, atol=1e-12)
    assert np.abs(model.transition_weights - TRANSITION_WEIGHTS).max() > 1e-4


def test_mountain_car_hand_features_are_exact(car_data: Any) -> None:
    core = MountainCarCore()
    assert car_data.n_episodes == 4
    hand = fit_linear_dynamics(car_data, core, "hand")
    poor = fit_linear_dynamics(car_data, core, "poor")
    assert_allclose(hand.transition_weights, HAND_WEIGHTS, atol=1e-10, rtol=0)
    assert_allclose(hand.reward_weights, [-1.0, 0, 0, 0, 0, 0], atol=1e-10)

    rng = np.random.default_rng(6)
    states = np.column_stack([rng.uniform(-1.15, 0.45, 2000), rng.uniform(-0.06, 0.06, 2000)])
    actions = rng.integers(0, 2, 2000)
    true = core.step(states, actions, rng).state
    interior = (np.abs(true[:, 1]) < 0.07) & (true[:, 0] > -1.2) & (true[:, 0] < 0.6)
    assert interior.sum() > 1900
    hand_next, hand_reward = hand.predict(states[interior], actions[interior])
    poor_next, _ = poor.predict(states[interior], actions[interior])
    assert np.abs(hand_next - true[interior]).max() < 1e-10
    assert_allclose(hand_reward, -1.0, atol=1e-10)
    # Without cos 3x the velocity update is off by a large fraction of the 0.0025 gravity term.
    assert np.abs(poor_next[:, 1] - true[interior, 1]).max() > 5e-4


class WallCore(MountainCarCore):
    """Mountain car started fast towards the left wall, so the data contain clipped steps."""

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        return np.column_stack([rng.uniform(-1.19, -1.0, n), rng.uniform(-0.07, -0.03, n)])


def test_saturated_steps_are_left_out_of_the_transition_fit() -> None:
    core = WallCore()
    data = rollout(core, SOFTMAX, np.zeros((1, 16)), 4, np.random.default_rng(7), horizon=100)
    nxt = data.observations[:, 1:][data.mask]
    assert (nxt[:, 0] == -1.2).sum() >= 4  # every episode hits the wall
    kept = fit_linear_dynamics(data, core, "hand")
    assert_allclose(kept.transition_weights, HAND_WEIGHTS, atol=1e-10, rtol=0)
    fitted_all = fit_linear_dynamics(data, core, "hand", drop_saturated=False)
    assert np.abs(fitted_all.transition_weights - HAND_WEIGHTS).max() > 1e-4


def test_model_roll_outs_stop_at_the_terminal_set(car_data: Any) -> None:
    core = MountainCarCore()
    model = fit_linear_dynamics(car_data, core, "hand")
    thetas = np.stack([PUMP, np.zeros(16)])
    sim = model_rollouts(model, core, SOFTMAX, thetas, 40, 400, np.random.default_rng(8))
    assert sim.returns.shape == sim.lengths.shape == sim.terminated.shape == (2, 40)
    assert sim.final_observations.shape == (2, 40, 2)
    assert sim.terminated[0].all() and sim.lengths[0].max() < 250
    assert not sim.terminated[1].all()
    assert_array_equal(core.terminal(sim.final_observations), sim.terminated)
    assert (sim.lengths[~sim.terminated] == 400).all()
    assert (sim.lengths[sim.terminated] < 400).all()
    assert_allclose(sim.returns, -sim.lengths, atol=1e-8)  # −1 per step, none after the end


def test_clipping_keeps_a_divergent_model_finite() -> None:
    core = LinearCore(threshold=np.inf)
    doubling = np.zeros((6, 2))
    doubling[1:3] = 2.0 * np.eye(2)
    squares = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    model = LinearDynamicsModel(
        features=default_features(core),
        transition_weights=doubling,
        reward_weights=squares,
        start_observations=np.ones((1, 2)),
        low=np.full(2, -10.0),
        high=np.full(2, 10.0),
    )
    horizon = 2000  # 2**2000 overflows: unclipped, the return would be inf
    m = model_returns(model, core, GAUSSIAN, np.zeros(2), 3, horizon, 0)
    # States 2, 4, 8, then 10 (clipped) forever; reward s1'² + s2'².
    assert_allclose(m, [2 * (4 + 16 + 64) + 200.0 * (horizon - 3)], rtol=1e-12)


def test_shapes_and_common_random_numbers(linear_data: Any) -> None:
    model, _ = linear_data
    core = LinearCore()
    thetas = np.random.default_rng(10).uniform(-1.0, 1.0, size=(5, 2))
    assert model_returns(model, core, GAUSSIAN, thetas[0], 7, 10, 0).shape == (1,)
    batch = model_returns(model, core, GAUSSIAN, thetas, 7, 10, 11)
    assert batch.shape == (5,) and np.isfinite(batch).all()
    assert_array_equal(batch, model_returns(model, core, GAUSSIAN, thetas, 7, 10, 11))
    # m(θ) is a function of θ alone: evaluated alone, or in another batch order, it is equal.
    alone = [model_returns(model, core, GAUSSIAN, t, 7, 10, 11)[0] for t in thetas]
    assert_allclose(batch, alone, rtol=1e-12, atol=1e-12)
    reordered = model_returns(model, core, GAUSSIAN, thetas[::-1], 7, 10, 11)
    assert_allclose(reordered[::-1], batch, rtol=1e-12, atol=1e-12)
    assert not np.allclose(batch, model_returns(model, core, GAUSSIAN, thetas, 7, 10, 12))
    # A Generator is consumed, so two calls differ.
    rng = np.random.default_rng(0)
    first = model_returns(model, core, GAUSSIAN, thetas, 7, 10, rng)
    assert not np.allclose(first, model_returns(model, core, GAUSSIAN, thetas, 7, 10, rng))


def test_common_random_numbers_with_a_softmax_policy(car_data: Any) -> None:
    core = MountainCarCore()
    model = fit_linear_dynamics(car_data, core, "poor")
    thetas = np.stack([PUMP, np.zeros(16), -PUMP])
    batch = model_returns(model, core, SOFTMAX, thetas, 6, 200, 3)
    alone = [model_returns(model, core, SOFTMAX, t, 6, 200, 3)[0] for t in thetas]
    assert_allclose(batch, alone, rtol=1e-12)
    assert np.isfinite(batch).all() and (batch >= -200).all() and (batch <= 0).all()


def _gp_problem(seed: int, n: int = 12) -> tuple[FloatArray, FloatArray, np.random.Generator]:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-2.0, 2.0, size=(n, 2))
    sq = ((points[:, None] - points[None]) ** 2).sum(axis=-1)
    return np.exp(-0.5 * sq / 0.5**2), points, rng


def test_beta_is_the_likelihood_maximiser() -> None:
    K, _, rng = _gp_problem(0)
    y, m = rng.normal(size=12), rng.normal(size=12)
    for noise in (0.1, 0.0):
        cov = K + noise * np.eye(12) + 1e-10 * np.eye(12)
        beta = model_based_beta(y, m, K + 1e-10 * np.eye(12), noise)
        best = minimize_scalar(
            lambda b, cov=cov: -multivariate_normal.logpdf(y, mean=b * m, cov=cov),
            bracket=(-5.0, 5.0),
            options={"xtol": 1e-12},
        )
        assert abs(beta - best.x) < 1e-6
        explicit = (y @ np.linalg.solve(cov, m)) / (m @ np.linalg.solve(cov, m))
        assert_allclose(beta, explicit, rtol=1e-8)
    assert abs(model_based_beta(y, m, K, 0.1) - model_based_beta(y, m, K, 0.0)) > 1e-3
    assert_allclose(model_based_beta(3 * y, m, K, 0.1), 3 * model_based_beta(y, m, K, 0.1))
    assert_allclose(model_based_beta(y, 2 * m, K, 0.1), model_based_beta(y, m, K, 0.1) / 2)
    assert_allclose(model_based_beta(2.5 * m, m, K, 0.1), 2.5, rtol=1e-12)


def test_beta_near_one_for_a_good_model_and_zero_for_an_orthogonal_one() -> None:
    K, _, rng = _gp_problem(1)
    cov = K + 0.01 * np.eye(12)
    m = 5.0 * np.linalg.cholesky(cov) @ rng.normal(size=12)
    y = m + 0.01 * rng.normal(size=12)
    assert abs(model_based_beta(y, m, K, 0.01) - 1.0) < 0.02
    # m orthogonal to y in the (K + σ²I)⁻¹ inner product: no evidence for the model.
    v = rng.normal(size=12)
    c_inv = np.linalg.inv(cov)
    m_orth = v - (y @ c_inv @ v) / (y @ c_inv @ y) * y
    assert abs(model_based_beta(y, m_orth, K, 0.01)) < 1e-10


def test_bad_input_raises_naming_the_argument(linear_data: Any) -> None:
    model, data = linear_data
    core = LinearCore()
    with pytest.raises(ValueError, match="thetas"):
        model_returns(model, core, GAUSSIAN, np.zeros(3), 4, 10, 0)
    with pytest.raises(ValueError, match="n_rollouts"):
        model_returns(model, core, GAUSSIAN, np.zeros(2), 0, 10, 0)
    with pytest.raises(ValueError, match="horizon"):
        model_returns(model, core, GAUSSIAN, np.zeros(2), 4, 0, 0)
    with pytest.raises(ValueError, match="gamma"):
        model_returns(model, core, GAUSSIAN, np.zeros(2), 4, 10, 0, gamma=1.5)
    with pytest.raises(ValueError, match="rng"):
        model_returns(model, core, GAUSSIAN, np.zeros(2), 4, 10, -1)
    with pytest.raises(ValueError, match="policy"):
        model_returns(model, core, SOFTMAX, np.zeros(16), 4, 10, 0)
    with pytest.raises(ValueError, match="model"):
        wide = LinearGaussianPolicy(n_features=4, low=-1.0, high=1.0)
        model_returns(model, CartPoleCore(), wide, np.zeros(4), 4, 10, 0)
    with pytest.raises(ValueError, match="trajectories"):
        fit_linear_dynamics([], core)
    with pytest.raises(ValueError, match="ridge"):
        fit_linear_dynamics(data, core, ridge=-1.0)
    with pytest.raises(ValueError, match="box_margin"):
        fit_linear_dynamics(data, core, box_margin=-1.0)
    with pytest.raises(ValueError, match="kind"):
        fit_linear_dynamics(data, core, "fancy")
    with pytest.raises(ValueError, match='kind="hand" is not defined for CartPoleCore'):
        default_features(CartPoleCore(), "hand")
    with pytest.raises(ValueError, match="start_observations"):
        LinearDynamicsModel(
            features=ModelFeatures(
                LinearTransitionFeatures(core.action_space),
                QuadraticRewardFeatures(core.action_space),
            ),
            transition_weights=np.zeros((6, 2)),
            reward_weights=np.zeros(7),
            start_observations=np.zeros((1, 3)),
            low=-np.ones(2),
            high=np.ones(2),
        )
    K = np.eye(3)
    with pytest.raises(ValueError, match="m is identically zero"):
        model_based_beta(np.ones(3), np.zeros(3), K, 0.1)
    with pytest.raises(ValueError, match="K must be"):
        model_based_beta(np.ones(3), np.ones(3), np.eye(2), 0.1)
    with pytest.raises(ValueError, match="noise"):
        model_based_beta(np.ones(3), np.ones(3), K, -0.1)
    with pytest.raises(ValueError, match="m must have the shape of y"):
        model_based_beta(np.ones(3), np.ones(4), K, 0.1)
    with pytest.raises(ValueError, match="positive definite"):
        model_based_beta(np.ones(3), np.ones(3), -K, 0.0)
