"""Trajectory-divergence estimators of the behaviour-based kernel against exact enumeration.

The reference is a tiny episodic MDP (two live states, one absorbing terminal state, three
actions, horizon 3) whose every trajectory can be listed with its exact probability
P(ξ | θ) = P_0(s_0) Π_t π(a_t | s_t, θ) P(s_{t+1} | s_t, a_t), so KL(P(ξ|θ_i) ‖ P(ξ|θ_j)) and
D are exact sums. Trajectories are drawn from that exact distribution and turned into
:class:`~bayesrl.envs.rollout.Trajectories` records, so the bank is built by the public
builder; the log-probabilities are computed here with an independent numpy softmax.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from bayesrl.envs import make_core
from bayesrl.envs.rollout import Trajectories, rollout
from bayesrl.models.divergence import (
    new_policy_divergence,
    new_policy_kl,
    observed_divergence,
    observed_kl,
    trajectory_log_likelihood,
)
from bayesrl.models.policy import SoftmaxPolicy, policy_for
from bayesrl.models.trajectory_bank import TrajectoryBank

N_LIVE, TERMINAL, N_ACTIONS, HORIZON = 2, 2, 3, 3
N_FEATURES = N_LIVE + 1  # one-hot of the live state and a bias
POLICY = SoftmaxPolicy(n_features=N_FEATURES, n_actions=N_ACTIONS)


def features(obs: np.ndarray) -> np.ndarray:
    """φ(s): one-hot of the live state (zeros in the terminal state) and a constant 1."""
    state = obs[..., 0].astype(np.int64)
    onehot = (state[..., None] == np.arange(N_LIVE)).astype(np.float64)
    return np.concatenate([onehot, np.ones((*state.shape, 1))], axis=-1)


def log_pi(theta: np.ndarray, state: int) -> np.ndarray:
    """Independent numpy log π(· | s, θ) for the ``(action, feature)`` parameter layout."""
    logits = theta.reshape(N_ACTIONS, N_FEATURES) @ features(np.array([[state]]))[0]
    return logits - np.log(np.exp(logits - logits.max()).sum()) - logits.max()


@dataclass(frozen=True)
class Enumeration:
    """Every trajectory of the MDP: padded arrays plus the θ-free log-probability."""

    states: np.ndarray  # M x (T+1) observed states (final state repeated after the end)
    actions: np.ndarray  # M x T
    mask: np.ndarray  # M x T
    log_env: np.ndarray  # M: log P_0(s_0) + Σ_t log P(s_{t+1} | s_t, a_t)

    def step_log_probs(self, theta: np.ndarray) -> np.ndarray:
        """``M x T`` log π(a_t | s_t, θ), zero at padded steps."""
        table = np.stack([log_pi(theta, s) for s in range(N_LIVE)])
        live = np.minimum(self.states[:, :-1], N_LIVE - 1)
        return np.where(self.mask, table[live, self.actions], 0.0)

    def log_prob(self, theta: np.ndarray) -> np.ndarray:
        """``M`` exact log P(ξ | θ), including the start and transition terms."""
        return self.log_env + self.step_log_probs(theta).sum(axis=1)


def enumerate_mdp() -> Enumeration:
    rng = np.random.default_rng(5)
    start = np.array([0.6, 0.4])
    # P(s' | s, a) over (live 0, live 1, terminal); every action keeps a chance to go on.
    transition = rng.dirichlet(np.ones(N_LIVE + 1) * 2.0, size=(N_LIVE, N_ACTIONS))
    rows: list[tuple[list[int], list[int], float]] = []

    def extend(states: list[int], actions: list[int], log_p: float) -> None:
        if states[-1] == TERMINAL or len(actions) == HORIZON:
            rows.append((states, actions, log_p))
            return
        for a, s_next in itertools.product(range(N_ACTIONS), range(N_LIVE + 1)):
            p = transition[states[-1], a, s_next]
            extend([*states, s_next], [*actions, a], log_p + np.log(p))

    for s0 in range(N_LIVE):
        extend([s0], [], float(np.log(start[s0])))
    m = len(rows)
    states = np.empty((m, HORIZON + 1), dtype=np.int64)
    actions = np.zeros((m, HORIZON), dtype=np.int64)
    mask = np.zeros((m, HORIZON), dtype=bool)
    for k, (s, a, _) in enumerate(rows):
        states[k] = s + [s[-1]] * (HORIZON + 1 - len(s))
        actions[k, : len(a)] = a
        mask[k, : len(a)] = True
    return Enumeration(states, actions, mask, np.array([lp for *_, lp in rows]))


MDP = enumerate_mdp()
THETAS = np.array(
    [
        [1.0, -0.5, 0.0, -0.5, 0.8, 0.0, 0.0, 0.0, 0.0],
        [-0.5, 1.0, 0.0, 0.8, -0.6, 0.0, 0.0, 0.0, 0.3],
        [0.0, 0.0, 0.8, 0.0, 0.0, -0.4, 0.9, 0.5, 0.0],
    ]
)
THETA_NEW = np.array([0.6, -0.2, 0.1, -0.2, 0.5, 0.0, 0.2, 0.1, -0.1])
# Softmax logits are invariant to adding one vector to every action's parameters, so this
# perturbation moves only the first action against the others.
THETA_MOVED = THETA_NEW + np.array([0.0, -0.6, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def exact_kl(theta_p: np.ndarray, theta_q: np.ndarray) -> float:
    p, q = MDP.log_prob(theta_p), MDP.log_prob(theta_q)
    return float(np.sum(np.exp(p) * (p - q)))


def sample(thetas: np.ndarray, n_each: int, rng: np.random.Generator) -> Trajectories:
    """``n_each`` trajectories of each row of ``thetas``, drawn from the exact P(ξ | θ)."""
    picks = np.concatenate(
        [rng.choice(len(MDP.log_env), n_each, p=np.exp(MDP.log_prob(th))) for th in thetas]
    )
    theta_index = np.repeat(np.arange(len(thetas)), n_each)
    log_probs = np.concatenate([MDP.step_log_probs(th) for th in thetas])[
        picks + len(MDP.log_env) * theta_index
    ]
    mask = MDP.mask[picks]
    return Trajectories(
        observations=MDP.states[picks][..., None].astype(np.float64),
        actions=MDP.actions[picks],
        rewards=np.zeros(mask.shape),
        log_probs=log_probs,
        mask=mask,
        terminated=MDP.states[picks, -1] == TERMINAL,
        theta=thetas,
        theta_index=theta_index,
    )


def test_enumeration_is_a_distribution_with_early_termination() -> None:
    for theta in (*THETAS, THETA_NEW):
        assert np.exp(MDP.log_prob(theta)).sum() == pytest.approx(1.0, abs=1e-12)
    lengths = MDP.mask.sum(axis=1)
    assert set(lengths.tolist()) == {1, 2, 3}


def test_monte_carlo_estimate_converges_to_the_exact_divergence(rng) -> None:
    n_each = 20_000
    bank = TrajectoryBank.from_trajectories(sample(THETAS, n_each, rng), features)
    kl_hat = observed_kl(POLICY, bank).numpy()
    d_hat = observed_divergence(POLICY, bank, eps=0.0).numpy()
    n = len(THETAS)
    kl = np.array([[exact_kl(THETAS[i], THETAS[j]) for j in range(n)] for i in range(n)])
    # Standard error of the mean of log P_i/P_j under P_i, exactly from the enumeration.
    se = np.zeros((n, n))
    for i, j in itertools.product(range(n), repeat=2):
        p, q = MDP.log_prob(THETAS[i]), MDP.log_prob(THETAS[j])
        se[i, j] = np.sqrt(np.sum(np.exp(p) * (p - q - kl[i, j]) ** 2) / n_each)
    off = ~np.eye(n, dtype=bool)
    assert np.all(kl[off] > 0.05) and np.all(se[off] < 0.03 * kl[off])
    np.testing.assert_array_less(np.abs(kl_hat - kl)[off], 4 * se[off])
    assert np.all(np.diag(kl_hat) == 0.0)
    # D̂ − D ≈ δ_ij / (2√KL_ij) + δ_ji / (2√KL_ji), the two samples independent.
    d = np.sqrt(kl) + np.sqrt(kl.T)
    se_d = np.sqrt(se**2 / (4 * np.where(off, kl, 1)) + se.T**2 / (4 * np.where(off, kl.T, 1)))
    np.testing.assert_array_less(np.abs(d_hat - d)[off], 4 * se_d[off])
    np.testing.assert_array_equal(d_hat, d_hat.T)
    assert np.all(np.diag(d_hat) == 0.0)


def test_importance_sampled_estimate_converges_to_the_exact_divergence(rng) -> None:
    theta_j = THETAS[0]
    kl_fwd, kl_rev = exact_kl(THETA_NEW, theta_j), exact_kl(theta_j, THETA_NEW)
    d = np.sqrt(kl_fwd) + np.sqrt(kl_rev)
    # Delta-method standard deviation of one trajectory's contribution to D̂: the
    # self-normalised forward estimate has influence w (log w − KL_fwd), the plain
    # reverse mean −log w − KL_rev; they share the samples of θ_j.
    p_j = np.exp(MDP.log_prob(theta_j))
    log_w = MDP.log_prob(THETA_NEW) - MDP.log_prob(theta_j)
    influence = np.exp(log_w) * (log_w - kl_fwd) / (2 * np.sqrt(kl_fwd)) + (-log_w - kl_rev) / (
        2 * np.sqrt(kl_rev)
    )
    sd_one = np.sqrt(np.sum(p_j * influence**2))
    replicates, rmse = 20, []
    sizes = (30, 300, 3000, 30_000)
    for n_each in sizes:
        # Each replicate is its own observed "policy" with θ_j, so one call estimates all.
        bank = TrajectoryBank.from_trajectories(
            sample(np.repeat(theta_j[None], replicates, 0), n_each, rng), features
        )
        d_hat = new_policy_divergence(POLICY, THETA_NEW, bank, eps=0.0).numpy()
        rmse.append(np.sqrt(np.mean((d_hat - d) ** 2)))
        if n_each == sizes[-1]:
            fwd, rev = (x.numpy() for x in new_policy_kl(POLICY, THETA_NEW, bank))
            assert abs(fwd.mean() - kl_fwd) < 0.01 * kl_fwd
            assert abs(rev.mean() - kl_rev) < 0.01 * kl_rev
            assert np.all(np.abs(d_hat - d) < 4 * sd_one / np.sqrt(n_each))
    # Error falls like 1/√E: by ≈ √10 per tenfold sample size.
    assert all(b < a / 2 for a, b in itertools.pairwise(rmse))
    assert 0.6 < rmse[-1] / (sd_one / np.sqrt(sizes[-1])) < 1.4


def test_identical_policies_have_zero_divergence_and_pairs_are_symmetric(rng) -> None:
    thetas = np.stack([THETAS[0], THETAS[0], THETAS[1]])
    bank = TrajectoryBank.from_trajectories(
        [sample(thetas[:2], 400, rng), sample(thetas[2:], 250, rng)], features
    )
    d_hat = observed_divergence(POLICY, bank).numpy()
    assert d_hat[0, 1] < 1e-9 and d_hat[1, 0] < 1e-9
    np.testing.assert_array_equal(d_hat, d_hat.T)
    assert np.all(np.diag(d_hat) == 0.0)
    assert d_hat[0, 2] > 0.3 and d_hat[1, 2] > 0.3


def test_new_policy_at_an_observed_theta_has_zero_divergence(rng) -> None:
    bank = TrajectoryBank.from_trajectories(sample(THETAS, 300, rng), features)
    d_hat = new_policy_divergence(POLICY, bank.theta, bank).numpy()
    np.testing.assert_allclose(np.diag(d_hat), 0.0, atol=1e-9)
    assert np.all(d_hat[~np.eye(3, dtype=bool)] > 0.3)
    # The reverse IS term at θ = θ_j over ξ_i is the observed KL̂(i ‖ j) itself.
    forward, reverse = new_policy_kl(POLICY, bank.theta, bank)
    np.testing.assert_allclose(np.diag(forward.numpy()), 0.0, atol=1e-12)
    np.testing.assert_allclose(reverse.T.numpy(), observed_kl(POLICY, bank).numpy(), atol=1e-12)


@pytest.mark.parametrize("max_elements", [2**24, 1])
def test_gradient_matches_finite_differences(rng, max_elements: int) -> None:
    bank = TrajectoryBank.from_trajectories(sample(THETAS[:2], 200, rng), features)
    theta = torch.tensor(np.stack([-THETA_NEW, 2 * THETA_MOVED]), requires_grad=True)
    forward, reverse = new_policy_kl(POLICY, theta, bank)
    assert torch.all(forward > 0.02) and torch.all(reverse > 0.02)  # away from the kink at 0

    def divergence(t: torch.Tensor) -> torch.Tensor:
        return new_policy_divergence(POLICY, t, bank, max_elements=max_elements)

    assert torch.autograd.gradcheck(divergence, (theta,), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_smoothed_root_keeps_the_gradient_finite_at_zero_divergence(rng) -> None:
    bank = TrajectoryBank.from_trajectories(sample(THETAS, 100, rng), features)
    theta = torch.tensor(THETAS[1], requires_grad=True)
    new_policy_divergence(POLICY, theta, bank)[1].backward()
    assert theta.grad is not None and torch.all(torch.isfinite(theta.grad))


def test_batches_equal_one_at_a_time_and_chunking_changes_nothing(rng) -> None:
    bank = TrajectoryBank.from_trajectories(sample(THETAS, 80, rng), features)
    batch = torch.tensor(rng.normal(scale=0.5, size=(5, POLICY.dim)))
    d_batch = new_policy_divergence(POLICY, batch, bank)
    assert d_batch.shape == (5, 3)
    single = torch.stack([new_policy_divergence(POLICY, t, bank) for t in batch])
    torch.testing.assert_close(d_batch, single, rtol=0, atol=1e-13)
    torch.testing.assert_close(
        new_policy_divergence(POLICY, batch, bank, max_elements=1), d_batch, rtol=0, atol=1e-13
    )
    assert new_policy_divergence(POLICY, batch.reshape(5, 1, -1), bank).shape == (5, 1, 3)
    assert new_policy_divergence(POLICY, batch[0].numpy(), bank).shape == (3,)
    log_lik = trajectory_log_likelihood(POLICY, batch, bank)
    assert log_lik.shape == (5, bank.n_trajectories)

    # Chunked gradients (checkpointed chunks) equal the single-chunk gradients.
    grads = []
    for max_elements in (2**24, 1):
        theta = batch.clone().requires_grad_(True)
        new_policy_divergence(POLICY, theta, bank, max_elements=max_elements).sum().backward()
        grads.append(theta.grad)
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-12)


# Softmax, linear-Gaussian (continuous cart-pole) and factored softmax (three arm joints).
@pytest.mark.parametrize(
    "env_id", ["bayesrl/MountainCar-v0", "bayesrl/CartPole-v0", "bayesrl/PlanarArm-v0"]
)
def test_bank_from_rollouts_and_append(env_id: str, rng) -> None:
    core = make_core(env_id, max_steps=40)
    policy = policy_for(core)
    first = rollout(core, policy, rng.uniform(-1, 1, (2, policy.dim)), 3, rng, horizon=25)
    second = rollout(core, policy, rng.uniform(-1, 1, policy.dim), 4, rng, horizon=40)
    bank = TrajectoryBank.from_trajectories(first, core.features)
    d_first = observed_divergence(policy, bank)
    assert (bank.n_policies, bank.n_trajectories, bank.horizon) == (2, 6, first.mask.shape[1])

    bank.append(second, core.features)
    assert bank.n_policies == 3 and bank.counts.tolist() == [3, 3, 4]
    assert bank.horizon == max(first.mask.shape[1], second.mask.shape[1])
    # The recorded behaviour log-likelihood is what the torch evaluation gives at the owner.
    own = trajectory_log_likelihood(policy, bank.theta, bank)[bank.owner, range(10)]
    torch.testing.assert_close(own, bank.log_likelihood, rtol=0, atol=1e-10)
    # Padding the step axis when appending changes none of the earlier estimates.
    d_all = observed_divergence(policy, bank)
    torch.testing.assert_close(d_all[:2, :2], d_first, rtol=0, atol=1e-12)
    rebuilt = TrajectoryBank.from_trajectories([first, second], core.features)
    torch.testing.assert_close(observed_divergence(policy, rebuilt), d_all, rtol=0, atol=0)


def empty_bank() -> TrajectoryBank:
    return TrajectoryBank(
        features=torch.zeros(0, HORIZON, N_FEATURES),
        actions=torch.zeros(0, HORIZON, dtype=torch.int64),
        mask=torch.zeros(0, HORIZON, dtype=torch.bool),
        owner=torch.zeros(0, dtype=torch.int64),
        theta=torch.zeros(0, POLICY.dim),
        log_likelihood=torch.zeros(0),
    )


def test_empty_bank_is_rejected_then_grows_by_append(rng) -> None:
    bank = empty_bank()
    with pytest.raises(ValueError, match="bank"):
        observed_divergence(POLICY, bank)
    with pytest.raises(ValueError, match="bank"):
        new_policy_divergence(POLICY, THETA_NEW, bank)
    bank.append(sample(THETAS[:1], 5, rng), features)
    assert new_policy_divergence(POLICY, THETA_NEW, bank).shape == (1,)


def test_bad_input_raises_value_error_naming_the_argument(rng) -> None:
    bank = TrajectoryBank.from_trajectories(sample(THETAS, 5, rng), features)
    with pytest.raises(ValueError, match="theta"):
        new_policy_divergence(POLICY, np.zeros(POLICY.dim + 1), bank)
    with pytest.raises(ValueError, match="theta"):
        trajectory_log_likelihood(POLICY, torch.tensor(0.0), bank)
    with pytest.raises(ValueError, match="trajectories"):
        TrajectoryBank.from_trajectories([], features)
    with pytest.raises(ValueError, match="policy"):
        observed_divergence(SoftmaxPolicy(n_features=N_FEATURES, n_actions=2), bank)
    with pytest.raises(ValueError, match="eps"):
        new_policy_divergence(POLICY, THETA_NEW, bank, eps=-1.0)
    with pytest.raises(ValueError, match="max_elements"):
        trajectory_log_likelihood(POLICY, THETA_NEW, bank, max_elements=0)
    with pytest.raises(ValueError, match="owner"):
        TrajectoryBank(
            bank.features,
            bank.actions,
            bank.mask,
            torch.zeros_like(bank.owner),
            bank.theta,
            bank.log_likelihood,
        )
    with pytest.raises(ValueError, match="features"):
        bank.append(sample(THETAS[:1], 2, rng), lambda obs: features(obs)[..., :2])


@pytest.mark.parametrize(
    ("env_id", "horizon"),
    [
        ("bayesrl/CartPole-v0", 80),  # linear-Gaussian: sufficient statistics
        ("bayesrl/MountainCar-v0", 60),  # softmax, two actions (the softplus normaliser)
        ("bayesrl/Acrobot-v0", 40),  # softmax, three actions (the shifted log-sum-exp)
        ("bayesrl/PlanarArm-v0", 30),  # softmax, three controllers
    ],
)
def test_fast_paths_equal_the_step_by_step_log_likelihood(env_id: str, horizon: int) -> None:
    """The linear-Gaussian and softmax fast paths are identities: same values and gradients
    as ``policy.log_prob`` step by step, and each episode's recorded log-likelihood."""
    from bayesrl.models.divergence import _log_likelihood_chunk

    core = make_core(env_id, max_steps=horizon)
    policy = policy_for(core)
    rng = np.random.default_rng(5)
    traj = rollout(core, policy, rng.uniform(-1, 1, size=(4, policy.dim)), 3, rng)
    bank = TrajectoryBank.from_trajectories(traj, core.features)
    theta = torch.tensor(rng.uniform(-3, 3, size=(6, policy.dim)), requires_grad=True)
    fast = trajectory_log_likelihood(policy, theta, bank)
    slow = _log_likelihood_chunk(policy, bank, theta)
    torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-8)
    (g_fast,) = torch.autograd.grad(fast.sum(), theta)
    (g_slow,) = torch.autograd.grad(slow.sum(), theta)
    torch.testing.assert_close(g_fast, g_slow, rtol=1e-10, atol=1e-8)
    own = trajectory_log_likelihood(policy, torch.as_tensor(traj.theta), bank)
    torch.testing.assert_close(
        own[bank.owner, torch.arange(bank.n_trajectories)], bank.log_likelihood
    )
    if isinstance(policy, SoftmaxPolicy):
        from bayesrl.models.divergence import _softmax_statistics

        _, steps, _ = _softmax_statistics(policy, bank)
        assert steps.shape[0] == int(bank.mask.sum())  # padded steps are skipped


def _enumerated_bank(theta: np.ndarray) -> TrajectoryBank:
    """Every trajectory of the MDP once, all owned by the one policy ``theta``."""
    m = len(MDP.log_env)
    mask = MDP.mask
    return TrajectoryBank.from_trajectories(
        Trajectories(
            observations=MDP.states[..., None].astype(np.float64),
            actions=MDP.actions,
            rewards=np.zeros(mask.shape),
            log_probs=MDP.step_log_probs(theta),
            mask=mask,
            terminated=MDP.states[:, -1] == TERMINAL,
            theta=theta[None],
            theta_index=np.zeros(m, dtype=np.int64),
        ),
        features,
    )


def test_per_state_kl_sums_have_the_exact_trajectory_kl_as_expectation() -> None:
    """The chain rule behind the Rao-Blackwellised estimator: over ξ ~ P(ξ|θ_j), the reverse
    sums Σ_t KL(π_j ‖ π_θ)(s_t) average to KL(P_j ‖ P_θ) exactly, and over ξ ~ P(ξ|θ) the
    forward sums to KL(P_θ ‖ P_j) (start and transition terms cancel); checked by summing
    over every trajectory with its exact probability."""
    from bayesrl.models.divergence import trajectory_step_kl

    theta_j = THETAS[0]
    bank = _enumerated_bank(theta_j)
    log_lik, forward, reverse = (x.numpy() for x in trajectory_step_kl(POLICY, THETA_NEW, bank))
    np.testing.assert_allclose(log_lik, MDP.step_log_probs(THETA_NEW).sum(axis=1), atol=1e-12)
    p_j, p_new = np.exp(MDP.log_prob(theta_j)), np.exp(MDP.log_prob(THETA_NEW))
    assert np.sum(p_j * reverse) == pytest.approx(exact_kl(theta_j, THETA_NEW), abs=1e-12)
    assert np.sum(p_new * forward) == pytest.approx(exact_kl(THETA_NEW, theta_j), abs=1e-12)
    assert forward.min() >= 0 and reverse.min() >= 0
    # The importance weights w = P(ξ|θ)/P(ξ|θ_j) carry the forward sums to θ's distribution.
    w = np.exp(log_lik - bank.log_likelihood.numpy())
    assert np.sum(p_j * w * forward) == pytest.approx(exact_kl(THETA_NEW, theta_j), abs=1e-12)


def test_rao_blackwell_estimate_converges_with_a_smaller_error_than_the_log_ratio(rng) -> None:
    theta_j = THETAS[0]
    kl_fwd, kl_rev = exact_kl(THETA_NEW, theta_j), exact_kl(theta_j, THETA_NEW)
    replicates, n_each = 40, 300
    bank = TrajectoryBank.from_trajectories(
        sample(np.repeat(theta_j[None], replicates, 0), n_each, rng), features
    )
    errors = {}
    for estimator in ("log-ratio", "rao-blackwell"):
        fwd, rev = (x.numpy() for x in new_policy_kl(POLICY, THETA_NEW, bank, estimator=estimator))
        assert abs(rev.mean() - kl_rev) < 0.05 * kl_rev
        assert abs(fwd.mean() - kl_fwd) < 0.05 * kl_fwd
        errors[estimator] = np.sqrt(np.mean((rev - kl_rev) ** 2))
    assert errors["rao-blackwell"] < 0.5 * errors["log-ratio"]


def test_rao_blackwell_divergence_is_smooth_through_an_observed_policy(rng) -> None:
    """With one episode, the log-ratio KL̂(θ ‖ θ_j) is linear in θ near θ_j and changes sign
    there (D̂ = r(|log w|): a kink); the per-state sums are quadratic, ≥ 0, on both sides."""
    bank = TrajectoryBank.from_trajectories(sample(THETAS[:1], 1, rng), features)
    direction = THETA_MOVED - THETA_NEW
    steps = np.array([-2e-3, -1e-3, 1e-3, 2e-3])
    theta = THETAS[0] + steps[:, None] * direction
    fwd, rev = (x.numpy()[:, 0] for x in new_policy_kl(POLICY, theta, bank))
    assert np.sign(fwd[0]) == -np.sign(fwd[-1])  # the log-ratio crosses zero at θ_j
    fwd, rev = (
        x.numpy()[:, 0] for x in new_policy_kl(POLICY, theta, bank, estimator="rao-blackwell")
    )
    for kl in (fwd, rev):
        assert kl.min() > 0
        np.testing.assert_allclose(kl[[0, 3]] / kl[[1, 2]], 4.0, rtol=0.01)  # ∝ step²


@pytest.mark.parametrize("env_id", ["bayesrl/MountainCar-v0", "bayesrl/PlanarArm-v0"])
def test_two_action_per_state_kl_matches_the_general_softmax(env_id: str, rng) -> None:
    """The Bernoulli form (two actions per controller) against log-softmax by brute force over
    the padded steps."""
    from bayesrl.models.divergence import trajectory_step_kl

    core = make_core(env_id, max_steps=25)
    policy = policy_for(core)
    assert isinstance(policy, SoftmaxPolicy) and policy.n_actions == 2
    bank = TrajectoryBank.from_trajectories(
        rollout(core, policy, rng.normal(size=(3, policy.dim)), 2, rng), core.features
    )
    theta = torch.as_tensor(rng.normal(size=(4, policy.dim)))
    log_lik, forward, reverse = trajectory_step_kl(policy, theta, bank)

    log_p = torch.log_softmax(  # b x N x T x K x A
        torch.einsum("bkaf,ntf->bntka", policy.unflatten(theta), bank.features), dim=-1
    )
    log_q = torch.log_softmax(  # N x T x K x A, each trajectory's own policy
        torch.einsum("nkaf,ntf->ntka", policy.unflatten(bank.theta[bank.owner]), bank.features),
        dim=-1,
    )
    mask = bank.mask[..., None]
    expect_fwd = ((log_p.exp() * (log_p - log_q)).sum(-1) * mask).sum(dim=(-1, -2))
    expect_rev = ((log_q.exp() * (log_q - log_p)).sum(-1) * mask).sum(dim=(-1, -2))
    torch.testing.assert_close(forward, expect_fwd, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(reverse, expect_rev, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(
        log_lik, trajectory_log_likelihood(policy, theta, bank), rtol=1e-10, atol=1e-10
    )


def test_gaussian_per_state_kl_is_the_closed_form(rng) -> None:
    from bayesrl.models.divergence import trajectory_step_kl

    core = make_core("bayesrl/CartPole-v0", max_steps=25)
    policy = policy_for(core)
    bank = TrajectoryBank.from_trajectories(
        rollout(core, policy, rng.normal(size=(3, policy.dim)), 2, rng), core.features
    )
    theta = torch.as_tensor(rng.normal(size=(4, policy.dim)))
    _, forward, reverse = trajectory_step_kl(policy, theta, bank)
    delta = theta[:, None, :] - bank.theta[bank.owner][None]  # b x N x d (one action)
    mean_gap = torch.einsum("bnf,ntf->bnt", delta, bank.features)
    expected = 0.5 * (mean_gap**2 * bank.mask).sum(-1) / policy.noise_std**2
    torch.testing.assert_close(forward, expected, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(reverse, expected, rtol=1e-10, atol=1e-12)


def test_unknown_estimator_is_refused() -> None:
    bank = _enumerated_bank(THETAS[0])
    with pytest.raises(ValueError, match="estimator must be one of log-ratio, rao-blackwell"):
        new_policy_kl(POLICY, THETA_NEW, bank, estimator="exact")


@pytest.mark.parametrize(
    "env_id", ["bayesrl/MountainCar-v0", "bayesrl/PlanarArm-v0", "bayesrl/Acrobot-v0"]
)
def test_per_state_kl_gradients_match_finite_differences(env_id: str, rng) -> None:
    """Both softmax forms (two actions: the Bernoulli one; three: the general one) under
    autograd, which L-BFGS-B relies on, against central finite differences."""
    from bayesrl.models.divergence import trajectory_step_kl

    core = make_core(env_id, max_steps=8)
    policy = policy_for(core)
    bank = TrajectoryBank.from_trajectories(
        rollout(core, policy, rng.normal(size=(2, policy.dim)), 2, rng), core.features
    )
    theta = torch.as_tensor(rng.normal(size=(2, policy.dim))).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda t: torch.stack(trajectory_step_kl(policy, t, bank)), (theta,), eps=1e-6, atol=1e-6
    )


@pytest.mark.parametrize("estimator", ["log-ratio", "rao-blackwell"])
def test_one_sided_divergences_grow_with_the_bank_as_if_computed_afresh(
    estimator: str, rng
) -> None:
    from bayesrl.models.divergence import one_sided_divergences

    core = make_core("bayesrl/MountainCar-v0", max_steps=30)
    policy = policy_for(core)
    thetas = rng.normal(size=(7, policy.dim))
    bank = TrajectoryBank.from_trajectories(
        rollout(core, policy, thetas[:3], 2, rng), core.features
    )
    first = one_sided_divergences(policy, bank, estimator=estimator)
    assert first.shape == (3, 3)
    for part in (thetas[3:4], thetas[4:]):
        bank.append(rollout(core, policy, part, 2, rng), core.features)
        grown = one_sided_divergences(policy, bank, estimator=estimator)
        fresh = new_policy_divergence(policy, bank.theta, bank, estimator=estimator)
        torch.testing.assert_close(grown, fresh, rtol=1e-10, atol=1e-10)  # diagonal: round-off
        torch.testing.assert_close(grown[:3, :3], first, rtol=0, atol=0)  # kept, not redone
    assert one_sided_divergences(policy, bank, estimator=estimator) is grown  # cached


def test_a_policy_range_of_the_bank_keeps_its_trajectories_and_renumbers_them(rng) -> None:
    core = make_core("bayesrl/MountainCar-v0", max_steps=20)
    policy = policy_for(core)
    bank = TrajectoryBank.from_trajectories(
        rollout(core, policy, rng.normal(size=(4, policy.dim)), 2, rng), core.features
    )
    part = bank.policies(1, 3)
    rows = (bank.owner == 1) | (bank.owner == 2)
    assert part.n_policies == 2 and part.n_trajectories == int(rows.sum())
    torch.testing.assert_close(part.theta, bank.theta[1:3], rtol=0, atol=0)
    torch.testing.assert_close(part.features, bank.features[rows], rtol=0, atol=0)
    assert torch.equal(part.owner, bank.owner[rows] - 1)
    torch.testing.assert_close(
        trajectory_log_likelihood(policy, bank.theta[1:3], part),
        trajectory_log_likelihood(policy, bank.theta[1:3], bank)[:, rows],
        rtol=0,
        atol=1e-12,
    )
    with pytest.raises(ValueError, match=r"policies \[3, 3\) must be a non-empty range"):
        bank.policies(3, 3)
