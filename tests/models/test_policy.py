"""Policy log-probabilities: one definition, three array libraries, closed-form gradients."""

from __future__ import annotations

import numpy as np
import pytensor
import pytensor.tensor as pt
import pytest
import torch
from scipy.stats import chisquare

from bayesrl.envs import make_core
from bayesrl.models.policy import LinearGaussianPolicy, SoftmaxPolicy, policy_for

POLICIES = [
    SoftmaxPolicy(n_features=8, n_actions=2),
    SoftmaxPolicy(n_features=4, n_actions=3),
    SoftmaxPolicy(n_features=2, n_actions=2, n_factors=3),
    LinearGaussianPolicy(n_features=4, noise_std=0.3),
    LinearGaussianPolicy(n_features=3, action_dim=2, noise_std=0.5),
]


def _data(policy, rng: np.random.Generator, n: int = 50):
    theta = rng.normal(size=(n, policy.dim))
    phi = rng.normal(size=(n, policy.n_features))
    actions = policy.sample(theta, phi, rng)
    return theta, phi, actions


@pytest.mark.parametrize("policy", POLICIES, ids=repr)
def test_numpy_torch_pytensor_agree(policy, rng) -> None:
    theta, phi, actions = _data(policy, rng)
    ref = policy.log_prob(theta, phi, actions)
    via_torch = policy.log_prob(
        torch.from_numpy(theta), torch.from_numpy(phi), torch.from_numpy(actions)
    )
    t_theta, t_phi = pt.matrix("theta"), pt.matrix("phi")
    t_actions = pt.tensor("a", dtype=actions.dtype, shape=(None,) * actions.ndim)
    fn = pytensor.function([t_theta, t_phi, t_actions], policy.log_prob(t_theta, t_phi, t_actions))
    np.testing.assert_allclose(via_torch.numpy(), ref, atol=1e-6, rtol=0)
    np.testing.assert_allclose(fn(theta, phi, actions), ref, atol=1e-6, rtol=0)
    assert ref.shape == (len(theta),)


@pytest.mark.parametrize("policy", POLICIES, ids=repr)
def test_closed_form_gradient_matches_autograd(policy, rng) -> None:
    theta, phi, actions = _data(policy, rng, n=20)
    t_theta = torch.from_numpy(theta).requires_grad_(True)
    policy.log_prob(t_theta, torch.from_numpy(phi), torch.from_numpy(actions)).sum().backward()
    np.testing.assert_allclose(
        policy.grad_log_prob(theta, phi, actions), t_theta.grad.numpy(), atol=1e-10
    )


@pytest.mark.parametrize("policy", POLICIES[:3], ids=repr)
def test_pytensor_gradient_matches_closed_form(policy, rng) -> None:
    theta, phi, actions = _data(policy, rng, n=10)
    t_theta = pt.matrix("theta")
    grad = pytensor.grad(policy.log_prob(t_theta, phi, actions).sum(), t_theta)
    np.testing.assert_allclose(
        pytensor.function([t_theta], grad)(theta),
        policy.grad_log_prob(theta, phi, actions),
        atol=1e-10,
    )


def test_softmax_probabilities_by_hand() -> None:
    policy = SoftmaxPolicy(n_features=2, n_actions=2)
    # logits: θ_0·φ = 0, θ_1·φ = log 3  ->  P = (1/4, 3/4)
    theta = np.array([1.0, -1.0, np.log(3.0) + 1.0, -1.0])
    phi = np.array([1.0, 1.0])
    np.testing.assert_allclose(policy.probs(theta, phi)[0], [0.25, 0.75])
    np.testing.assert_allclose(policy.log_prob(theta, phi, np.array(1)), np.log(0.75))
    factored = SoftmaxPolicy(n_features=2, n_actions=2, n_factors=2)
    both = np.concatenate([theta, -theta])
    np.testing.assert_allclose(factored.log_prob(both, phi, np.array([1, 0])), 2 * np.log(0.75))


def test_linear_gaussian_log_density_by_hand() -> None:
    policy = LinearGaussianPolicy(n_features=2, noise_std=2.0)
    theta, phi, a = np.array([1.0, 2.0]), np.array([0.5, 0.25]), np.array([3.0])
    # mean 1.0, z = 1.0: log N = -0.5 - log 2 - 0.5 log 2π
    expected = -0.5 - np.log(2.0) - 0.5 * np.log(2 * np.pi)
    np.testing.assert_allclose(policy.log_prob(theta, phi, a), expected)


@pytest.mark.parametrize("policy", POLICIES[:3], ids=repr)
def test_softmax_sampling_frequencies(policy, rng) -> None:
    theta = rng.normal(size=policy.dim)
    phi = rng.normal(size=policy.n_features)
    n = 40_000
    actions = policy.sample(
        np.broadcast_to(theta, (n, policy.dim)), np.broadcast_to(phi, (n, policy.n_features)), rng
    )
    actions = actions.reshape(n, -1)
    p = policy.probs(theta, phi)
    for k in range(policy.n_factors):
        counts = np.bincount(actions[:, k], minlength=policy.n_actions)
        assert chisquare(counts, n * p[k]).pvalue > 1e-3


def test_linear_gaussian_sampling_moments(rng) -> None:
    policy = LinearGaussianPolicy(n_features=2, noise_std=0.3)
    theta, phi = np.array([0.5, -1.0]), np.array([2.0, 0.5])
    draws = policy.sample(np.broadcast_to(theta, (50_000, 2)), phi, rng)
    assert draws.mean() == pytest.approx(0.5, abs=0.01)
    assert draws.std() == pytest.approx(0.3, abs=0.01)


def test_many_parameter_vectors_against_many_states(rng) -> None:
    policy = SoftmaxPolicy(n_features=4, n_actions=3)
    thetas, phis = rng.normal(size=(7, policy.dim)), rng.normal(size=(11, 4))
    actions = rng.integers(0, 3, size=11)
    table = policy.log_prob(thetas[:, None], phis[None], actions[None])
    assert table.shape == (7, 11)
    np.testing.assert_allclose(
        table[3], policy.log_prob(np.broadcast_to(thetas[3], (11, 12)), phis, actions)
    )


def test_bad_parameter_shapes_are_rejected() -> None:
    policy = SoftmaxPolicy(n_features=8, n_actions=2)
    with pytest.raises(ValueError, match="theta must have last dimension 16"):
        policy.log_probs(np.zeros(15), np.zeros(8))
    with pytest.raises(ValueError, match="phi must have last dimension 8"):
        policy.log_probs(np.zeros(16), np.zeros(4))
    with pytest.raises(ValueError, match="n_actions must be at least 2"):
        SoftmaxPolicy(n_features=3, n_actions=1)
    with pytest.raises(ValueError, match="noise_std"):
        LinearGaussianPolicy(n_features=3, noise_std=0.0)


@pytest.mark.parametrize(
    ("env_id", "dim"),
    [
        ("bayesrl/MountainCar-v0", 16),
        ("bayesrl/Acrobot-v0", 12),
        ("bayesrl/CartPole-v0", 4),
        ("bayesrl/PlanarArm-v0", 12),
        ("bayesrl/Bicycle-v0", 100),
    ],
)
def test_thesis_policy_dimensions(env_id: str, dim: int) -> None:
    assert policy_for(make_core(env_id)).dim == dim


def test_cartpole_discrete_policy_has_12_parameters() -> None:
    assert policy_for(make_core("bayesrl/CartPole-v0", action_mode="discrete")).dim == 12


def test_sampling_with_non_finite_parameters_raises() -> None:
    """A NaN θ made every probability NaN, and inverse-CDF sampling then chose action 0."""
    policy = SoftmaxPolicy(n_features=3, n_actions=2)
    rng = np.random.default_rng(0)
    phi = np.ones((4, 3))
    theta = np.zeros((4, policy.dim))
    assert policy.sample(theta, phi, rng).shape == (4,)
    theta[2, 1] = np.nan
    with pytest.raises(ValueError, match="theta holds 1 non-finite value"):
        policy.sample(theta, phi, rng)
    with pytest.raises(ValueError, match="phi holds 1 non-finite value"):
        policy.sample(np.zeros(policy.dim), np.array([1.0, np.inf, 0.0]), rng)
    gaussian = LinearGaussianPolicy(n_features=3)
    with pytest.raises(ValueError, match=r"LinearGaussianPolicy\.sample: .* theta holds"):
        gaussian.sample(np.array([0.0, np.nan, 1.0]), phi, rng)
