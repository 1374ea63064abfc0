"""The return-GP declarations: kernels by hand, the model-based mean, the builder."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesrl.models.return_gp import (
    ARDLinearKernel,
    ModelBasedMean,
    return_gp,
    squared_exponential_kernel,
)


def test_squared_exponential_is_eq_5_3_with_a_single_rho() -> None:
    kernel = squared_exponential_kernel(3, rho=2.5)
    a = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64)
    b = torch.tensor([[0.5, 0.0, -0.1]], dtype=torch.float64)
    base = kernel.base_kernel(a, b).to_dense().item()
    assert base == pytest.approx(np.exp(-0.5 * 2.5 * (0.16 + 0.04 + 0.16)))
    assert not kernel.base_kernel.raw_lengthscale.requires_grad
    ard = squared_exponential_kernel(3)
    assert ard.base_kernel.lengthscale.shape == (1, 3)
    with pytest.raises(ValueError, match="rho must be positive"):
        squared_exponential_kernel(3, rho=0.0)


def test_ard_linear_kernel_by_hand() -> None:
    kernel = ARDLinearKernel(2)
    kernel.initialize(
        raw_variances=kernel.raw_variances_constraint.inverse_transform(torch.tensor([2.0, 0.5]))
    )
    a = torch.tensor([[1.0, 2.0], [0.0, -1.0]])
    b = torch.tensor([[3.0, -1.0]])
    np.testing.assert_allclose(
        kernel(a, b).to_dense().detach().numpy(), [[2 * 3 - 0.5 * 2], [0.5]], rtol=1e-6
    )
    np.testing.assert_allclose(
        kernel(a, a, diag=True).detach().numpy(), [2 + 0.5 * 4, 0.5], rtol=1e-6
    )


def test_model_based_mean_with_an_exact_simulator_predicts_the_returns() -> None:
    """β = 1 and m(θ) = η(θ): the posterior mean is the simulator, even far from the data."""

    def eta(theta: np.ndarray) -> np.ndarray:
        return 10.0 * np.sin(2 * theta[:, 0]) - 3.0 * theta[:, 1] ** 2

    x = torch.tensor([[0.1, 0.2], [-0.4, 0.5], [0.7, -0.9]], dtype=torch.float64)
    y = torch.as_tensor(eta(x.numpy()))[:, None]
    mean = ModelBasedMean(eta, beta=1.0)
    model = return_gp(x, y, squared_exponential_kernel(2, rho=1.0), mean)
    model.eval()
    assert mean.shift == pytest.approx(float(y.mean()))
    assert mean.scale == pytest.approx(float(y.std()))
    test = torch.tensor([[-0.9, -0.9], [0.95, 0.3]], dtype=torch.float64)
    predicted = model.posterior(test).mean.detach().numpy().ravel()
    np.testing.assert_allclose(predicted, eta(test.numpy()), rtol=1e-6)
    mean.beta = 0.0  # no simulator: the prior falls back to the data mean
    far = model.posterior(torch.tensor([[5.0, 5.0]], dtype=torch.float64)).mean.item()
    assert far == pytest.approx(float(y.mean()), rel=1e-3)


def test_model_based_mean_caches_simulations() -> None:
    calls: list[int] = []

    def simulate(theta: np.ndarray) -> np.ndarray:
        calls.append(len(theta))
        return theta.sum(-1)

    mean = ModelBasedMean(simulate)
    x = torch.tensor([[0.1, 0.2], [0.3, 0.4]], dtype=torch.float64)
    mean(x)
    mean(x)
    mean(torch.tensor([[0.1, 0.2], [0.0, 0.0]], dtype=torch.float64))
    assert calls == [2, 1]


def test_builder_checks_shapes() -> None:
    with pytest.raises(ValueError, match="train_Y n x 1"):
        return_gp(torch.zeros(3, 2), torch.zeros(3), squared_exponential_kernel(2, 1.0))


def _bank_and_kernel(
    alpha: float = 1.0,
    episodes: int = 3,
    gram_estimator: str = "importance",
    divergence: str = "log-ratio",
):
    from bayesrl.envs import MountainCarCore
    from bayesrl.envs.rollout import rollout
    from bayesrl.models.policy import policy_for
    from bayesrl.models.return_gp import BehaviourKernel
    from bayesrl.models.trajectory_bank import TrajectoryBank

    core = MountainCarCore(max_steps=30)
    policy = policy_for(core)
    rng = np.random.default_rng(0)
    thetas = rng.uniform(-1, 1, size=(4, policy.dim))
    bank = TrajectoryBank.from_trajectories(
        rollout(core, policy, thetas, episodes, rng), core.features
    )
    kernel = BehaviourKernel(
        policy, bank, alpha=alpha, gram_estimator=gram_estimator, divergence=divergence
    )
    return policy, bank, kernel, torch.as_tensor(thetas)


def _observed_d(policy, bank, gram_estimator: str, divergence: str = "log-ratio") -> torch.Tensor:
    from bayesrl.models.divergence import new_policy_divergence, observed_divergence

    if gram_estimator == "own":
        return observed_divergence(policy, bank, estimator=divergence)
    # [i, j]: θ_i on ξ_j
    one_sided = new_policy_divergence(policy, bank.theta, bank, estimator=divergence)
    return (0.5 * (one_sided + one_sided.T)).fill_diagonal_(0.0)


@pytest.mark.parametrize(
    ("gram_estimator", "episodes", "indefinite", "divergence"),
    # Measured smallest eigenvalue of exp(−0.5 D̂): log-ratio 0.10 (importance, 3 episodes),
    # 0.18 (own, 3 episodes), −0.0019 (own, 1 episode: exp(−αD̂) is not a kernel there);
    # rao-blackwell 0.10 (importance, 1 episode), 0.17 (own, 3 episodes).
    [
        ("importance", 3, False, "log-ratio"),
        ("own", 3, False, "log-ratio"),
        ("own", 1, True, "log-ratio"),
        ("importance", 1, False, "rao-blackwell"),
        ("own", 3, False, "rao-blackwell"),
    ],
)
def test_behaviour_kernel_on_observed_policies_is_the_projected_exp_minus_alpha_d(
    gram_estimator: str, episodes: int, indefinite: bool, divergence: str
) -> None:
    policy, bank, kernel, x = _bank_and_kernel(
        alpha=0.5, episodes=episodes, gram_estimator=gram_estimator, divergence=divergence
    )
    gram = kernel(x, x).to_dense().detach().numpy()
    raw = np.exp(-0.5 * _observed_d(policy, bank, gram_estimator, divergence).numpy())
    values, vectors = np.linalg.eigh(raw)
    assert (values.min() < kernel.psd_floor) == indefinite  # the case this parameter is for
    assert np.linalg.eigvalsh(gram).min() >= kernel.psd_floor * (1 - 1e-9)
    if indefinite:  # the nearest PSD matrix: eigenvalues clipped at the floor
        clipped = np.maximum(values, kernel.psd_floor)
        np.testing.assert_allclose(gram, (vectors * clipped) @ vectors.T, rtol=0, atol=1e-12)
        assert np.linalg.norm(gram - raw) == pytest.approx(np.linalg.norm(clipped - values))
        assert np.abs(gram - raw).max() > 1e-4  # the projection did change the matrix
    else:  # already PSD: unchanged
        np.testing.assert_allclose(gram, raw, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(np.diag(gram), 1.0, atol=1e-12)


@pytest.mark.parametrize("divergence", ["log-ratio", "rao-blackwell"])
def test_behaviour_kernel_for_new_policies_uses_the_importance_sampled_divergence(
    divergence: str,
) -> None:
    from bayesrl.models.divergence import new_policy_divergence

    policy, bank, kernel, x = _bank_and_kernel(divergence=divergence)
    new = torch.zeros(1, policy.dim, dtype=torch.float64, requires_grad=True)
    cross = kernel(new, x).to_dense()
    expected = torch.exp(-new_policy_divergence(policy, new, bank, estimator=divergence))
    torch.testing.assert_close(cross, expected)
    torch.testing.assert_close(kernel(x, new).to_dense(), expected.transpose(-1, -2))
    assert kernel(new, new).to_dense().item() == 1.0
    cross.sum().backward()
    assert new.grad is not None and torch.isfinite(new.grad).all() and new.grad.abs().sum() > 0
    two_new = torch.stack([torch.zeros(policy.dim), torch.ones(policy.dim)]).double()
    with pytest.raises(ValueError, match="use q=1 acquisition"):
        kernel(two_new, two_new).to_dense()


def test_behaviour_kernel_keeps_candidates_on_observed_policies_in_the_graph() -> None:
    """A candidate equal to an evaluated θ uses the data-based estimate (zero gradient), and
    a batch of only such candidates can still be differentiated (BoTorch's L-BFGS-B step)."""
    _, _, kernel, x = _bank_and_kernel()
    candidate = x[:2].clone().requires_grad_(True)
    k = kernel(candidate, x).to_dense()
    torch.testing.assert_close(k.detach(), kernel.observed_gram()[:2])
    (grad,) = torch.autograd.grad(k.sum(), candidate)
    assert torch.equal(grad, torch.zeros_like(grad))


def test_with_one_episode_the_importance_gram_is_half_the_own_trajectory_one() -> None:
    """One trajectory per policy: on ξ_j, log w = −KL̂(j‖i), so the self-normalised forward
    term is −KL̂(j‖i), the reverse +KL̂(j‖i), and D̂_j(θ_i) = r(|KL̂(j‖i)|) exactly (r(x ≤ 0)
    = 0). The symmetrised importance estimate is ½[r(|KL̂(i‖j)|) + r(|KL̂(j‖i)|)]: half the
    own-trajectory D̂ = r(KL̂(i‖j)) + r(KL̂(j‖i)) where both KL̂ are positive. That halving is
    what made candidates look twice as close to the data under "own"."""
    from bayesrl.models.divergence import DEFAULT_EPS, _smooth_root, observed_kl

    policy, bank, kernel, _ = _bank_and_kernel(episodes=1)
    own = _bank_and_kernel(episodes=1, gram_estimator="own")[2].observed_distances()
    kl = observed_kl(policy, bank)
    root = _smooth_root(kl.abs(), DEFAULT_EPS)
    expected = (0.5 * (root + root.T)).fill_diagonal_(0.0)
    torch.testing.assert_close(kernel.observed_distances(), expected, atol=1e-12, rtol=1e-9)
    positive = (kl > 0) & (kl.T > 0)
    assert positive.any()  # a pair where the halving shows
    torch.testing.assert_close(
        kernel.observed_distances()[positive], 0.5 * own[positive], atol=1e-12, rtol=1e-9
    )


def test_unknown_gram_estimator_is_refused() -> None:
    from bayesrl.models.return_gp import BehaviourKernel

    policy, bank, _, _ = _bank_and_kernel()
    with pytest.raises(ValueError, match="gram_estimator must be 'importance' or 'own'"):
        BehaviourKernel(policy, bank, gram_estimator="mc")


def test_match_finds_bank_rows_exactly_including_signed_zeros() -> None:
    _, bank, kernel, x = _bank_and_kernel()
    probe = torch.stack([x[2], x[0] + 1e-12, x[3], x[1]])[None]
    assert kernel._match(probe).tolist() == [[2, -1, 3, 1]]
    bank.theta[0, 0] = 0.0
    kernel._index_cache = None
    negative_zero = bank.theta[:1].clone()
    negative_zero[0, 0] = -0.0
    assert kernel._match(negative_zero).tolist() == [0]  # −0.0 == 0.0, as with ==


@pytest.mark.parametrize("divergence", ["log-ratio", "rao-blackwell"])
def test_median_distance_is_the_median_of_the_distinct_pairs(divergence: str) -> None:
    policy, bank, kernel, _ = _bank_and_kernel(divergence=divergence)
    d = _observed_d(policy, bank, "importance", divergence)
    pairs = [float(d[i, j]) for i in range(4) for j in range(i + 1, 4)]
    assert kernel.median_distance() == pytest.approx(float(torch.tensor(pairs).median()))


def test_beta_keeps_its_value_while_the_returns_say_nothing_about_it() -> None:
    """fig5.4 run 5: the first policy returned −400 in the world and in the learned models,
    so the standardised m was exactly 0 and β's fit raised (ValueError: not identifiable).
    β stays 1 then, and is fitted once m varies."""
    from bayesrl.inference.return_gp import fit_return_gp

    def failing(theta: np.ndarray) -> np.ndarray:
        return np.full(len(theta), -400.0)

    x, y = torch.zeros(1, 2, dtype=torch.float64), torch.full((1, 1), -400.0, dtype=torch.float64)
    model = fit_return_gp(
        return_gp(x, y, squared_exponential_kernel(2, 1.0), ModelBasedMean(failing))
    )
    assert model.mean_module.beta == 1.0

    def half(theta: np.ndarray) -> np.ndarray:  # the world's deviations are twice these
        return -200.0 - 50.0 * theta[:, 0]

    x = torch.linspace(-1, 1, 8, dtype=torch.float64)[:, None].repeat(1, 2)
    y = -200.0 - 100.0 * x[:, :1]  # mean −200, so standardised y = 2 × standardised m
    model = fit_return_gp(return_gp(x, y, squared_exponential_kernel(2, 1.0), ModelBasedMean(half)))
    assert model.mean_module.beta == pytest.approx(2.0, rel=1e-6)


def test_output_scale_prior_keeps_a_good_mean_from_collapsing_the_kernel() -> None:
    """MBOA with an exact simulator and pure-noise residuals (seed 1): without the output-
    scale prior, maximum likelihood puts the output scale at 2.8e-9 (measured), so σ(θ) ≈ 0
    and expected improvement has nothing to explore with; the prior keeps it at ~7e-4."""
    from gpytorch.priors import GammaPrior

    from bayesrl.inference.return_gp import fit_return_gp
    from bayesrl.models.return_gp import OUTPUTSCALE_PRIOR

    rng = np.random.default_rng(1)

    def eta(theta: np.ndarray) -> np.ndarray:
        return 10.0 * np.sin(2 * theta[:, 0]) - 3.0 * theta[:, 1] ** 2

    x = torch.as_tensor(rng.uniform(-1, 1, size=(200, 2)))
    y = torch.as_tensor(eta(x.numpy()) + rng.normal(0, 1.0, size=200))[:, None]
    model = fit_return_gp(return_gp(x, y, squared_exponential_kernel(2, 1.0), ModelBasedMean(eta)))
    prior = {name: p for name, _, p, *_ in model.covar_module.named_priors()}
    assert isinstance(prior["outputscale_prior"], GammaPrior)
    assert float(prior["outputscale_prior"].concentration) == OUTPUTSCALE_PRIOR[0]
    assert float(model.covar_module.outputscale) > 1e-4


def test_fitted_alpha_has_a_finite_gradient_where_the_gram_matrix_is_the_identity() -> None:
    from bayesrl.models.return_gp import BehaviourKernel

    """At large α, exp(−αD̂) → I: an eigendecomposition's gradient (it divides by eigenvalue
    gaps) is NaN there, which once sent a cart-pole α fit to NaN; the diagonal shift is not."""
    policy, bank, _, _ = _bank_and_kernel()
    kernel = BehaviourKernel(policy, bank, alpha=1e4, fit_alpha=True)
    gram = kernel.observed_gram()
    torch.testing.assert_close(gram.detach(), torch.eye(4, dtype=torch.float64), atol=1e-5, rtol=0)
    (gram @ torch.arange(4.0, dtype=torch.float64)).sum().backward()
    assert torch.isfinite(kernel.raw_alpha.grad).all()
    assert torch.linalg.eigvalsh(gram.detach()).min() >= kernel.psd_floor * (1 - 1e-9)


def test_a_failed_alpha_fit_falls_back_to_the_starting_alpha(monkeypatch) -> None:
    """BoTorch gives up (ModelFittingError) while α is free: α stays at its start, the output
    scale and noise are still fitted, and a RuntimeWarning says so."""
    from botorch.exceptions.errors import ModelFittingError
    from gpytorch.kernels import ScaleKernel

    import bayesrl.inference.return_gp as fitting
    from bayesrl.models.return_gp import BehaviourKernel

    policy, bank, _, x = _bank_and_kernel()
    kernel = BehaviourKernel(policy, bank, alpha=0.3, fit_alpha=True)
    real_fit = fitting.fit_gpytorch_mll
    calls = []

    def fit_unless_alpha_is_free(mll):
        calls.append(kernel.raw_alpha.requires_grad)
        if kernel.raw_alpha.requires_grad:
            raise ModelFittingError("All attempts to fit the model have failed.")
        return real_fit(mll)

    monkeypatch.setattr(fitting, "fit_gpytorch_mll", fit_unless_alpha_is_free)
    y = torch.tensor([[1.0], [-0.5], [2.0], [0.3]], dtype=torch.float64)
    model = return_gp(x, y, ScaleKernel(kernel))
    before = float(model.likelihood.noise)
    with pytest.warns(RuntimeWarning, match="kept alpha at its starting value"):
        fitting.fit_return_gp(model)
    assert calls == [True, False]
    assert float(kernel.alpha) == pytest.approx(0.3)
    assert float(model.likelihood.noise) != before


def test_candidates_cross_covariances_are_shrunk_to_a_valid_joint_covariance() -> None:
    """One episode per policy (as in the BO loop), planar arm: without the shrinkage some
    candidates' predictive variance is negative (clamped by GPyTorch); with it every
    candidate keeps at least the fraction f of its prior variance, and the posterior mean
    obeys the Cauchy–Schwarz bound |k*ᵀ(K + τI)⁻¹y| ≤ √(1 − f) √(yᵀ(K + τI)⁻¹y)."""
    import warnings

    from gpytorch.kernels import ScaleKernel

    from bayesrl.envs import PlanarArmCore
    from bayesrl.envs.rollout import rollout
    from bayesrl.inference.return_gp import fit_return_gp
    from bayesrl.models.policy import policy_for
    from bayesrl.models.return_gp import BehaviourKernel
    from bayesrl.models.trajectory_bank import TrajectoryBank

    core = PlanarArmCore()
    policy = policy_for(core)
    rng = np.random.default_rng(3)
    thetas = rng.uniform(-1, 1, size=(16, policy.dim))
    record = rollout(core, policy, thetas, 1, rng)
    bank = TrajectoryBank.from_trajectories(record, core.features)
    kernel = BehaviourKernel(policy, bank, alpha=0.5, fit_alpha=True)
    y = torch.as_tensor(record.mean_returns())[:, None]
    model = fit_return_gp(return_gp(torch.as_tensor(thetas), y, ScaleKernel(kernel)))
    assert kernel._noise_source is not None
    candidates = torch.as_tensor(rng.uniform(-1, 1, size=(128, 1, policy.dim)))
    model.eval()
    means = float(model.outcome_transform.means.squeeze())
    stdv = float(model.outcome_transform.stdvs.squeeze())

    def standardised(shrink: bool) -> tuple[torch.Tensor, torch.Tensor]:
        source = kernel._noise_source
        kernel._noise_source = source if shrink else None
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = model.posterior(candidates)
        kernel._noise_source = source
        return (out.mean.squeeze() - means) / stdv, out.variance.squeeze() / stdv**2

    _, raw_variance = standardised(shrink=False)
    assert (raw_variance < 1e-8).any()  # GPyTorch's clamp: an indefinite joint covariance
    mean, variance = standardised(shrink=True)
    s = float(model.covar_module.outputscale)
    tau = float(model.likelihood.noise) / s
    assert variance.min() >= kernel.unexplained_floor * s * (1 - 1e-6)
    gram = kernel.observed_gram().detach() + tau * torch.eye(16, dtype=torch.float64)
    y_std = (y - means) / stdv
    energy = float(y_std.T @ torch.linalg.solve(gram, y_std))
    assert mean.abs().max() <= math.sqrt((1 - kernel.unexplained_floor) * energy) * (1 + 1e-6)


# -- the pooled behaviour kernel ---------------------------------------------------------
def _pooled(core, n: int = 6, seed: int = 0, **kwargs):
    from bayesrl.envs.rollout import rollout
    from bayesrl.models.policy import policy_for
    from bayesrl.models.return_gp import PooledBehaviourKernel
    from bayesrl.models.trajectory_bank import TrajectoryBank

    policy = policy_for(core)
    rng = np.random.default_rng(seed)
    thetas = rng.uniform(-1, 1, size=(n, policy.dim))
    record = rollout(core, policy, thetas, 1, rng)
    bank = TrajectoryBank.from_trajectories(record, core.features)
    return policy, bank, record, PooledBehaviourKernel(policy, bank, **kwargs), rng


def test_pooled_divergence_of_gaussian_policies_is_the_mean_trajectory_kl_by_hand() -> None:
    """Linear-Gaussian policies (cart-pole): with every visited state kept, D_S(θ, θ′) is
    2√((1/N) Σ_s ‖(W − W′)φ(s)‖² / 2σ²), summed by hand over the bank's real steps."""
    from bayesrl.envs import CartPoleCore

    policy, bank, _, kernel, rng = _pooled(CartPoleCore(max_steps=25), max_states=10**6, eps=0)
    a, b = (torch.as_tensor(rng.uniform(-1, 1, size=policy.dim)) for _ in range(2))
    phi = bank.features[bank.mask]
    delta = (a - b).reshape(policy.action_dim, policy.n_features)
    kl = ((phi @ delta.T) ** 2).sum() / (2 * policy.noise_std**2) / bank.n_trajectories
    d = kernel.distances(a[None], b[None])
    assert float(d) == pytest.approx(2 * math.sqrt(float(kl)), rel=1e-12)
    k = kernel(a[None], b[None]).to_dense()
    assert float(k) == pytest.approx(math.exp(-2 * math.sqrt(float(kl))), rel=1e-12)


def test_pooled_divergence_of_softmax_policies_is_the_kl_to_second_order() -> None:
    """Softmax policies (acrobot): for θ′ = θ + δ, D_S² / 4 is the per-state KL sum over
    the bank's states to O(δ³): the ratio tends to 1, its error shrinking with δ."""
    from bayesrl.envs import AcrobotCore

    policy, bank, _, kernel, rng = _pooled(AcrobotCore(max_steps=40), max_states=10**6, eps=0)
    theta = torch.as_tensor(rng.uniform(-1, 1, size=policy.dim))
    direction = torch.as_tensor(rng.standard_normal(policy.dim))
    phi = bank.features[bank.mask]
    errors = []
    for step in (1e-2, 1e-3):
        other = theta + step * direction
        p, q = (policy.log_probs(t, phi) for t in (theta, other))
        kl = float((p.exp() * (p - q)).sum()) / bank.n_trajectories
        d = float(kernel.distances(theta[None], other[None]))
        errors.append(abs(d**2 / 4 / kl - 1))
    assert errors[1] < 0.2 * errors[0]
    assert errors[1] < 1e-3


def test_pooled_gram_is_positive_definite_for_untried_policies_too() -> None:
    """Where the importance-sampled kernel has no covariance between two untried policies,
    the pooled one is an exponential kernel on an embedding: the joint Gram matrix of the
    bank's policies and 40 untried ones has no negative eigenvalue, and the GP's joint
    posterior over two untried policies is a valid 2 x 2 covariance."""
    from gpytorch.kernels import ScaleKernel

    from bayesrl.envs import PlanarArmCore
    from bayesrl.inference.return_gp import fit_return_gp

    policy, bank, record, kernel, rng = _pooled(PlanarArmCore(), n=12, alpha=0.05)
    untried = torch.as_tensor(rng.uniform(-1, 1, size=(40, policy.dim)))
    everyone = torch.cat([bank.theta, untried])
    gram = kernel(everyone, everyone).to_dense().detach()
    assert torch.allclose(torch.diagonal(gram), torch.ones(52, dtype=gram.dtype))
    assert float(torch.linalg.eigvalsh(gram).min()) > -1e-10
    # The bank's rows come from a cache and the matrix is assembled block by block, as
    # GPyTorch asks for it with a batch of candidates: the same numbers as directly.
    embedded = kernel.embed(everyone)
    squared = torch.cdist(embedded, embedded) ** 2
    eps = kernel.eps
    direct = torch.exp(-0.05 * 2 * (torch.sqrt(squared + eps) - math.sqrt(eps)))
    torch.testing.assert_close(gram, direct, rtol=0, atol=1e-7)
    batched = torch.cat([bank.theta.expand(40, -1, -1), untried[:, None, :]], dim=-2)
    blocks = kernel(batched, batched).to_dense().detach()
    torch.testing.assert_close(blocks[:, -1, :-1], direct[12:, :12], rtol=0, atol=1e-7)
    y = torch.as_tensor(record.mean_returns())[:, None]
    model = fit_return_gp(return_gp(bank.theta, y, ScaleKernel(kernel)), seed=0)
    with torch.no_grad():
        covariance = model.posterior(untried[None, :2]).mvn.covariance_matrix[0]
    assert float(torch.linalg.eigvalsh(covariance).min()) > 0


def test_pooled_state_sample_is_seeded_and_reweighted() -> None:
    """A capped sample of the visited states: the same for the same seed and bank, another
    for another seed, and reweighted so that the KL sum estimates the full one."""
    from bayesrl.envs import MountainCarCore
    from bayesrl.models.return_gp import PooledBehaviourKernel

    policy, bank, _, full, rng = _pooled(
        MountainCarCore(max_steps=200), n=10, eps=0, max_states=10**6
    )
    total = int(bank.mask.sum())
    samples = [
        PooledBehaviourKernel(policy, bank, max_states=500, seed=s, eps=0) for s in (0, 0, 1)
    ]
    assert full.states.shape[0] == total > 500
    assert all(k.states.shape[0] == 500 for k in samples)
    assert torch.equal(samples[0].states, samples[1].states)
    assert not torch.equal(samples[0].states, samples[2].states)
    x = torch.as_tensor(rng.uniform(-1, 1, size=(5, policy.dim)))
    exact = full.distances(x, bank.theta) ** 2
    estimate = torch.stack([k.distances(x, bank.theta) ** 2 for k in samples[::2]]).mean(0)
    assert float((estimate / exact - 1).abs().median()) < 0.1


def test_pooled_kernel_refuses_bad_arguments() -> None:
    from bayesrl.envs import CartPoleCore
    from bayesrl.models.policy import policy_for
    from bayesrl.models.return_gp import PooledBehaviourKernel

    policy, bank, *_ = _pooled(CartPoleCore(max_steps=10), n=2)
    for kwargs, message in [
        ({"alpha": 0.0}, "alpha must be positive"),
        ({"max_states": 0}, "max_states must be a positive integer"),
        ({"eps": -1.0}, "eps must be a non-negative"),
    ]:
        with pytest.raises(ValueError, match=message):
            PooledBehaviourKernel(policy, bank, **kwargs)
    with pytest.raises(ValueError, match="features must be S x"):
        from bayesrl.models.divergence import behaviour_embedding

        behaviour_embedding(policy_for(CartPoleCore()), bank.theta, bank.features[0, :, :2])
