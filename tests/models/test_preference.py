"""The preference likelihood: kernel, bank estimator, PyMC graph and its gradient."""

from __future__ import annotations

import numpy as np
import pymc as pm
import pytest
from scipy import special

from bayesrl.models.policy import LinearGaussianPolicy, SoftmaxPolicy
from bayesrl.models.preference import (
    PackedBank,
    PreferenceBank,
    bank_action_statistics,
    bank_log_density,
    bank_log_likelihood_and_gradient,
    expected_dissimilarity,
    log_likelihood,
    pack_bank,
    preference_model,
    state_action_distance,
    trajectory_distance,
)

POLICY = SoftmaxPolicy(n_features=3, n_actions=3)
Q, N, K = 4, 5, 6


def random_bank(rng: np.random.Generator) -> PreferenceBank:
    phi = rng.normal(size=(Q, N, K, 3))
    actions = rng.integers(0, 3, size=(Q, N, K))
    mask = np.ones((Q, N, K), dtype=bool)
    mask[0, 1, 4:] = False  # one trajectory that ended early
    return PreferenceBank(
        phi=phi,
        actions=actions,
        mask=mask,
        log_proposal=rng.normal(size=(Q, N)) - 5.0,
        dist_i=rng.uniform(0, 10, size=(Q, N)),
        dist_j=rng.uniform(0, 10, size=(Q, N)),
        y=rng.integers(0, 2, size=Q),
        action_stats=bank_action_statistics(POLICY, phi, actions, mask),
    )


def test_kernel_and_trajectory_distance_by_hand() -> None:
    obs = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    obs2 = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 3.0]])
    act, act2 = np.array([[1.0], [1.0]]), np.array([[1.0], [-1.0]])
    # states: 0 + 1 + 3; actions: 0 + 2 (the last state has no action)
    assert trajectory_distance(obs, act, obs2, act2) == pytest.approx(6.0)
    assert state_action_distance(obs[1], act[1], obs2[1], act2[1]) == pytest.approx(3.0)

    def squared(s, a, s2, a2):  # a replacement kernel
        return ((s - s2) ** 2).sum(-1) + ((a - a2) ** 2).sum(-1)

    assert trajectory_distance(obs, act, obs2, act2, squared) == pytest.approx(1 + 9 + 4)
    with pytest.raises(ValueError, match="K\\+1 states"):
        trajectory_distance(obs[:2], act, obs2, act2)


def test_bank_log_density_equals_the_policy_log_prob() -> None:
    rng = np.random.default_rng(0)
    bank = random_bank(rng)
    thetas = rng.normal(size=(7, POLICY.dim))
    expected = (
        POLICY.log_prob(thetas[:, None, None, None], bank.phi, bank.actions) * bank.mask
    ).sum(-1)
    np.testing.assert_allclose(bank_log_density(thetas, bank, POLICY), expected, rtol=1e-10)
    np.testing.assert_allclose(bank_log_density(thetas[2], bank, POLICY), expected[2], rtol=1e-10)


def test_dissimilarity_is_the_self_normalised_importance_estimate() -> None:
    rng = np.random.default_rng(1)
    bank = random_bank(rng)
    theta = rng.normal(size=POLICY.dim)
    log_w = bank_log_density(theta, bank, POLICY) - bank.log_proposal
    w = np.exp(log_w) / np.exp(log_w).sum(axis=1, keepdims=True)
    d_i, d_j = expected_dissimilarity(theta, bank, POLICY)
    np.testing.assert_allclose(d_i, (w * bank.dist_i).sum(1))
    np.testing.assert_allclose(d_j, (w * bank.dist_j).sum(1))
    sign = 2 * bank.y - 1
    np.testing.assert_allclose(
        log_likelihood(theta, bank, POLICY, sigma_r=2.0),
        np.log(special.ndtr(sign * (d_j - d_i) / 2.0)),
    )


@pytest.fixture(scope="module")
def compiled() -> tuple:
    bank = random_bank(np.random.default_rng(2))
    model = preference_model(bank, POLICY, prior_mu=0.5, prior_sigma=1.5, sigma_r=0.7)
    return bank, model, model.compile_logp(), model.compile_dlogp()


def test_pymc_log_density_is_prior_plus_likelihood(compiled: tuple) -> None:
    bank, model, logp, _ = compiled
    theta = np.random.default_rng(3).normal(size=POLICY.dim)
    prior = -0.5 * (((theta - 0.5) / 1.5) ** 2).sum() - POLICY.dim * np.log(
        1.5 * np.sqrt(2 * np.pi)
    )
    lik = log_likelihood(theta, bank, POLICY, sigma_r=0.7).sum()
    assert logp({"theta": theta}) == pytest.approx(prior + lik, rel=1e-6)
    assert set(model.named_vars_to_dims["theta"]) == {"param"}
    assert model.named_vars_to_dims["y_obs"] == ("query",)


def test_log_likelihood_gradient_against_finite_differences(compiled: tuple) -> None:
    _, _, logp, dlogp = compiled
    theta = np.random.default_rng(4).normal(size=POLICY.dim)
    grad = dlogp({"theta": theta})
    eps = 1e-6
    fd = np.array(
        [
            (logp({"theta": theta + eps * e}) - logp({"theta": theta - eps * e})) / (2 * eps)
            for e in np.eye(POLICY.dim)
        ]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)
    assert np.abs(grad).max() > 1e-3  # a non-trivial gradient


def test_pymc_log_density_stays_finite_when_logits_overflow_exp(compiled: tuple) -> None:
    # A fallen bicycle's features reach ~270, so a prior θ gives logits of ~800 > log(max
    # float) ≈ 709: PyTensor's rewritten ``pt.logsumexp(...).reshape`` returned inf there,
    # and inf · 0 on steps past an episode's end made the log-density NaN (SMC then failed).
    # The fixture's compiled functions are reused with the bank swapped by ``pm.set_data``.
    bank, model, logp, dlogp = compiled
    rng = np.random.default_rng(6)
    phi = 300.0 * bank.phi
    big = PreferenceBank(
        **{
            **bank.__dict__,
            "phi": phi,
            "action_stats": bank_action_statistics(POLICY, phi, bank.actions, bank.mask),
        }
    )
    thetas = rng.normal(size=(5, POLICY.dim)) * np.sqrt(2.0)
    logits = np.einsum("qnkf,paf->pqnka", phi, thetas.reshape(5, 3, 3))
    assert np.abs(logits).max() > 800.0  # the case the test is about
    lik = log_likelihood(thetas, big, POLICY, sigma_r=0.7).sum(axis=1)
    assert np.all(np.isfinite(lik))

    def swap(b: PreferenceBank) -> None:
        with model:
            pm.set_data({"phi": b.phi, "action_stats": b.action_stats})

    swap(big)
    try:
        for theta, expected in zip(thetas, lik, strict=True):
            prior = -0.5 * (((theta - 0.5) / 1.5) ** 2).sum() - POLICY.dim * np.log(
                1.5 * np.sqrt(2 * np.pi)
            )
            assert logp({"theta": theta}) == pytest.approx(prior + expected, rel=1e-6)
            assert np.all(np.isfinite(dlogp({"theta": theta})))
    finally:
        swap(bank)


def test_compiled_bank_gradient_is_the_pymc_models_log_likelihood_and_gradient(
    compiled: tuple,
) -> None:
    """The numba loops nutpie samples against PyTensor's graph of the same model: three
    actions (two contrasts per step) and a trajectory that ended early."""
    bank, _, logp, dlogp = compiled
    packed = pack_bank(bank, POLICY, sigma_r=0.7)
    rng = np.random.default_rng(8)
    for theta in rng.normal(size=(4, POLICY.dim)) * 1.5:
        prior = -0.5 * (((theta - 0.5) / 1.5) ** 2).sum() - POLICY.dim * np.log(
            1.5 * np.sqrt(2 * np.pi)
        )
        ll, grad = bank_log_likelihood_and_gradient(theta, packed)
        # PyMC's log Φ is not scipy's log_ndtr: they agree to ~3e-9 relative.
        assert ll == pytest.approx(logp({"theta": theta}) - prior, rel=1e-7)
        np.testing.assert_allclose(
            grad, dlogp({"theta": theta}) + (theta - 0.5) / 1.5**2, rtol=1e-6, atol=1e-8
        )
        assert np.abs(grad).max() > 1e-2
    # Masked steps are never read: garbage past an episode's end changes nothing.
    phi = bank.phi.copy()
    phi[0, 1, 4:] = 1e6
    ll, grad = bank_log_likelihood_and_gradient(
        theta, pack_bank(PreferenceBank(**{**bank.__dict__, "phi": phi}), POLICY, sigma_r=0.7)
    )
    ll0, grad0 = bank_log_likelihood_and_gradient(theta, packed)
    assert ll == pytest.approx(ll0, rel=1e-12)
    np.testing.assert_allclose(grad, grad0, rtol=1e-10)


def _central_differences(theta: np.ndarray, packed: PackedBank, eps: float = 1e-6) -> np.ndarray:
    """The gradient of the compiled bank log-likelihood by central differences."""
    return np.array(
        [
            (
                bank_log_likelihood_and_gradient(theta + eps * e, packed)[0]
                - bank_log_likelihood_and_gradient(theta - eps * e, packed)[0]
            )
            / (2 * eps)
            for e in np.eye(len(theta))
        ]
    )


def test_compiled_bank_gradient_with_two_actions() -> None:
    """The one-contrast case (mountain car, cart-pole) against numpy and finite differences."""
    policy = SoftmaxPolicy(n_features=3, n_actions=2)
    rng = np.random.default_rng(9)
    phi = rng.normal(size=(Q, N, K, 3))
    actions = rng.integers(0, 2, size=(Q, N, K))
    mask = np.ones((Q, N, K), dtype=bool)
    mask[2, 3, 2:] = False
    bank = PreferenceBank(
        phi=phi,
        actions=actions,
        mask=mask,
        log_proposal=rng.normal(size=(Q, N)),
        dist_i=rng.uniform(0, 10, size=(Q, N)),
        dist_j=rng.uniform(0, 10, size=(Q, N)),
        y=rng.integers(0, 2, size=Q),
        action_stats=bank_action_statistics(policy, phi, actions, mask),
    )
    packed = pack_bank(bank, policy)
    theta = rng.normal(size=policy.dim)
    ll, grad = bank_log_likelihood_and_gradient(theta, packed)
    assert ll == pytest.approx(log_likelihood(theta, bank, policy).sum(), rel=1e-10)
    np.testing.assert_allclose(grad, _central_differences(theta, packed), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("n_actions", [2, 3])
def test_compiled_bank_gradient_on_long_trajectories(n_actions: int) -> None:
    """A trajectory's log-partitions are summed as the logarithm of their product: over
    2000 steps of near-uniform logits the product is near 2**2000 or 3**2000, beyond
    float64, so the loop must fold it into the sum as it goes. Against numpy's per-step
    logsumexp and finite differences."""
    policy = SoftmaxPolicy(n_features=2, n_actions=n_actions)
    rng = np.random.default_rng(10)
    q, n, k = 2, 3, 2000
    phi = np.zeros((q, n, k, 2))
    phi[..., 0] = 1.0  # θ with equal blocks gives every action the same logit
    phi[0, 0, : k // 2, 1] = rng.normal(size=k // 2)
    actions = rng.integers(0, n_actions, size=(q, n, k))
    mask = np.ones((q, n, k), dtype=bool)
    mask[1, 2, 1500:] = False
    bank = PreferenceBank(
        phi=phi,
        actions=actions,
        mask=mask,
        log_proposal=-np.log(n_actions) * mask.sum(axis=-1) + rng.normal(size=(q, n)),
        dist_i=rng.uniform(0, 10, size=(q, n)),
        dist_j=rng.uniform(0, 10, size=(q, n)),
        y=np.array([1, 0]),
        action_stats=bank_action_statistics(policy, phi, actions, mask),
    )
    theta = np.tile([0.3, 0.0], n_actions) + 0.01 * rng.normal(size=2 * n_actions)
    packed = pack_bank(bank, policy)
    ll, grad = bank_log_likelihood_and_gradient(theta, packed)
    assert np.isfinite(ll) and np.all(np.isfinite(grad))
    assert ll == pytest.approx(log_likelihood(theta, bank, policy).sum(), rel=1e-9)
    np.testing.assert_allclose(grad, _central_differences(theta, packed), rtol=1e-5, atol=1e-7)


def test_model_rejects_bad_input() -> None:
    bank = random_bank(np.random.default_rng(5))
    with pytest.raises(ValueError, match="SoftmaxPolicy"):
        preference_model(bank, LinearGaussianPolicy(n_features=3))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sigma_r"):
        preference_model(bank, POLICY, sigma_r=-1.0)
    with pytest.raises(ValueError, match="responses"):
        PreferenceBank(**{**bank.__dict__, "y": np.array([0, 1, 2, 1])})
    with pytest.raises(ValueError, match="dist_j"):
        PreferenceBank(**{**bank.__dict__, "dist_j": np.zeros((Q, N + 1))})
