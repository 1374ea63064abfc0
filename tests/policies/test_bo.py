"""BOA and MBOA loops (algorithms 10, 11) on a synthetic return surface and a real domain."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import pytest
import torch
from gymnasium import spaces

from bayesrl.envs import CartPoleCore
from bayesrl.envs.core import BatchedCore, StepResult
from bayesrl.inference.acquisition import AcquisitionSettings
from bayesrl.models.policy import LinearGaussianPolicy, policy_for
from bayesrl.policies.bo import BOSettings, boa, boa_bbk, mboa
from bayesrl.policies.learners import PolicySearchProblem

OPTIMUM = np.array([0.35, -0.6])


def smooth_return(a: np.ndarray) -> np.ndarray:
    """A smooth 2-D surface on [-1, 1]^2 with its maximum 1 at OPTIMUM and a lesser bump."""
    main = np.exp(-3.0 * ((a - OPTIMUM) ** 2).sum(-1))
    side = 0.5 * np.exp(-8.0 * ((a - np.array([-0.7, 0.7])) ** 2).sum(-1))
    return main + side


class OneShotCore(BatchedCore):
    """A one-step episode whose reward is ``smooth_return`` of the 2-D action: with the policy
    a = θ·φ + ε, φ = (1), the expected return of θ is (almost exactly) smooth_return(θ)."""

    observation_names: ClassVar[tuple[str, ...]] = ("one",)

    def __init__(self) -> None:
        self.max_steps = 1
        self.n_features = 1
        self.observation_space = spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.ones((n, 1))

    def step(self, state: np.ndarray, action: Any, rng: np.random.Generator) -> StepResult:
        return StepResult(state, smooth_return(np.asarray(action)), np.ones(len(state), bool))

    def observe(self, state: np.ndarray) -> np.ndarray:
        return state

    def features(self, obs: np.ndarray) -> np.ndarray:
        return obs

    def terminal(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros(obs.shape[:-1], dtype=bool)


def test_boa_finds_the_maximum_of_a_smooth_2d_return() -> None:
    core = OneShotCore()
    policy = LinearGaussianPolicy(n_features=1, action_dim=2, noise_std=1e-3, low=-1.0, high=1.0)
    problem = PolicySearchProblem(core, policy, episodes=25)
    settings = BOSettings(initial_policies=3, rho=4.0)
    checkpoints = list(boa(problem, settings, np.random.default_rng(3)))
    assert [c.episodes for c in checkpoints] == list(range(1, 26))
    best = [c.info["incumbent_estimate"] for c in checkpoints]
    assert best == sorted(best)  # the incumbent never gets worse
    assert best[-1] > 0.99  # within 25 evaluations: |θ - optimum| ≲ 0.06
    first_good = next(i for i, v in enumerate(best) if v > 0.95) + 1
    assert first_good <= 15
    # Far better than 25 uniform draws typically do (P(max > 0.99) ≈ 0.4% per draw).
    rng = np.random.default_rng(3)
    assert smooth_return(rng.uniform(-1, 1, size=(25, 2))).max() < best[-1]


def _recorded_fits(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every return GP the BO loop fits, in order (the real fit, recorded)."""
    import bayesrl.policies.bo as bo_module

    fitted: list[Any] = []
    real_fit = bo_module.fit_return_gp

    def recording_fit(model: Any, seed: int | None = None) -> Any:
        fitted.append(real_fit(model, seed=seed))
        return fitted[-1]

    monkeypatch.setattr(bo_module, "fit_return_gp", recording_fit)
    return fitted


def _recorded_runs(monkeypatch: pytest.MonkeyPatch) -> list[tuple[np.ndarray, Any]]:
    """Every batch of policies the search rolls out and its trajectories, in order."""
    runs: list[tuple[np.ndarray, Any]] = []
    real_run = PolicySearchProblem.run_policies

    def recording_run(self: PolicySearchProblem, thetas: np.ndarray, rng: Any) -> Any:
        runs.append((np.array(thetas), real_run(self, thetas, rng)))
        return runs[-1][1]

    monkeypatch.setattr(PolicySearchProblem, "run_policies", recording_run)
    return runs


def _observed_returns(model: Any) -> torch.Tensor:
    """The GP's training returns in raw units (its targets are standardised)."""
    return model.outcome_transform.untransform(model.train_targets[:, None])[0].squeeze(-1)


def test_bbk_and_mboa_run_on_cartpole_and_report_beta(monkeypatch: pytest.MonkeyPatch) -> None:
    """Cart-pole, 6 episodes, seed 0. The behaviour kernel's GP follows its data (posterior
    mean at the evaluated policies within 0.5% of the return range, measured; a constant
    kernel gives one mean for all) and correlates most the two policies that both balance
    the pole (0.78 and 0.96, measured on two machines whose floating point sends the search
    apart; the least related pair below half that; a constant kernel makes every pair 1) —
    measured with the thesis's log-ratio estimator, whose search finds
    two balancing policies in these 6 episodes; the default Rao-Blackwellised one finds none
    here, and its GP follows its data as closely (within 0.4%, measured). MBOA's β is the
    maximum of the GP's marginal likelihood in β (measured 0.99, -0.09, 0.01, -0.25 over its
    four fits)."""
    from gpytorch.mlls import ExactMarginalLogLikelihood

    from bayesrl.models.return_gp import BehaviourKernel, ModelBasedMean

    fitted = _recorded_fits(monkeypatch)
    core = CartPoleCore(max_steps=200)
    problem = PolicySearchProblem(core, policy_for(core), episodes=6)
    # The importance-sampled kernel with a fitted α, the defaults these numbers were measured
    # under (the pooled kernel has its own tests in tests/models/test_return_gp.py).
    own = {"bbk_states": "own", "alpha_mode": "fitted"}
    settings = BOSettings(initial_policies=2, rollouts=4, **own)
    list(boa_bbk(problem, settings, np.random.default_rng(0)))
    assert len(fitted) == 4
    for model in fitted:
        with torch.no_grad():
            mean = model.posterior(model.train_inputs[0]).mean.squeeze(-1)
        y = _observed_returns(model)
        assert (mean - y).abs().max() < 0.01 * (y.max() - y.min())
    fitted.clear()
    settings = BOSettings(initial_policies=2, rollouts=4, bbk_divergence="log-ratio", **own)
    bbk = list(boa_bbk(problem, settings, np.random.default_rng(0)))
    assert [c.episodes for c in bbk] == list(range(1, 7))
    assert len(fitted) == 4  # one fit per policy after the two random ones
    for model in fitted:
        assert isinstance(model.covar_module.base_kernel, BehaviourKernel)
        with torch.no_grad():
            mean = model.posterior(model.train_inputs[0]).mean.squeeze(-1)
        y = _observed_returns(model)
        assert (mean - y).abs().max() < 0.05 * (y.max() - y.min())
    last = fitted[-1]
    x, y = last.train_inputs[0], _observed_returns(last)
    with torch.no_grad():
        gram = last.covar_module.base_kernel(x, x).to_dense()
    off = gram.masked_fill(torch.eye(len(x), dtype=torch.bool), -1.0)
    balancing = torch.nonzero(y > 1000.0).squeeze(-1).tolist()
    assert len(balancing) == 2  # two evaluated policies balance for all 200 steps
    assert divmod(int(off.argmax()), len(x)) in (tuple(balancing), tuple(balancing[::-1]))
    assert 0.5 < off.max() < 0.99  # a constant kernel: 1
    assert off[off >= 0].min() < 0.5 * off.max()

    fitted.clear()
    model_based = list(mboa(problem, settings, np.random.default_rng(0)))
    assert len(fitted) == 4
    for checkpoint, model in zip(model_based[2:], fitted, strict=True):
        prior_mean = model.mean_module
        assert isinstance(prior_mean, ModelBasedMean)
        beta = prior_mean.beta
        assert checkpoint.info["beta"] == beta
        # The marginal likelihood is quadratic in β: its vertex from three evaluations.
        mll = ExactMarginalLogLikelihood(model.likelihood, model)
        values = []
        for b in (beta - 0.1, beta, beta + 0.1):
            model.train()  # drop GPyTorch's caches, which depend on the prior mean
            prior_mean.beta = b
            with torch.no_grad():
                values.append(float(mll(model(*model.train_inputs), model.train_targets)))
        prior_mean.beta = beta
        model.eval()
        low, mid, high = values
        vertex = beta + 0.1 * (low - high) / (2.0 * (low - 2.0 * mid + high))
        assert mid > max(low, high)
        assert vertex == pytest.approx(beta, abs=1e-8)
    # Same initial policies (same seed) before the searches diverge.
    assert bbk[1].info["incumbent_estimate"] == model_based[1].info["incumbent_estimate"]


@pytest.mark.parametrize("mode", ["fixed", "median", "fitted"])
def test_alpha_modes_of_the_behaviour_kernel(mode: str) -> None:
    """fixed: α = alpha; median and fitted (its starting point): α·median D̂ = alpha."""
    from bayesrl.envs.rollout import rollout
    from bayesrl.models.trajectory_bank import TrajectoryBank
    from bayesrl.policies.bo import behaviour_kernel_for

    core = CartPoleCore(max_steps=50)
    problem = PolicySearchProblem(core, policy_for(core), episodes=6)
    rng = np.random.default_rng(0)
    thetas = rng.uniform(-1, 1, size=(5, problem.policy.dim))
    bank = TrajectoryBank.from_trajectories(
        rollout(core, problem.policy, thetas, 2, rng), core.features
    )
    kernel = behaviour_kernel_for(problem.policy, bank, BOSettings(alpha=0.7, alpha_mode=mode))
    alpha = float(kernel.alpha.detach())
    if mode == "fixed":
        assert alpha == pytest.approx(0.7)
    else:
        assert alpha * kernel.median_distance() == pytest.approx(0.7)
        assert kernel.median_distance() > 1.0  # cart-pole's D̂ is large: α = 1 is too wide
    assert kernel.raw_alpha.requires_grad == (mode == "fitted")
    with pytest.raises(ValueError, match="alpha_mode"):
        BOSettings(alpha_mode="mean")  # type: ignore[arg-type]


def test_max_policies_stops_the_search_early() -> None:
    core = OneShotCore()
    policy = LinearGaussianPolicy(n_features=1, action_dim=2, noise_std=1e-3, low=-1.0, high=1.0)
    problem = PolicySearchProblem(core, policy, episodes=50)
    checkpoints = list(
        boa(problem, BOSettings(initial_policies=2, max_policies=5), np.random.default_rng(0))
    )
    assert [c.episodes for c in checkpoints] == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("learner", [boa, boa_bbk, mboa])
def test_q_batches_are_distinct_policies_in_the_box(
    learner: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """q = 4 on cart-pole, 7 episodes: one random policy, then batches of 4 and of the 2
    episodes left, each rolled out as one batch; checkpoints count every episode."""
    core = CartPoleCore(max_steps=50)
    problem = PolicySearchProblem(core, policy_for(core), episodes=7)
    runs = _recorded_runs(monkeypatch)
    fast = AcquisitionSettings(restarts=2, raw_samples=32, lbfgs_maxiter=30, cma_generations=8)
    settings = BOSettings(q=4, rollouts=2, acq=fast)
    checkpoints = list(learner(problem, settings, np.random.default_rng(3)))
    assert [c.episodes for c in checkpoints] == list(range(1, 8))
    batches = [thetas for thetas, _ in runs]
    assert [len(b) for b in batches] == [1, 4, 2]
    for batch in batches[1:]:
        assert np.all(np.abs(batch) <= 1.0)
        gaps = np.abs(batch[:, None, :] - batch[None, :, :]).max(-1)
        assert gaps[~np.eye(len(batch), dtype=bool)].min() > 1e-3  # distinct policies
    # The incumbent is the best of all seven evaluated policies.
    assert checkpoints[-1].info["incumbent_estimate"] == max(
        c.info["incumbent_estimate"] for c in checkpoints
    )


def test_pooled_behaviour_kernel_batches_with_qlognei_not_fantasies(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """bbk_states=pooled has a joint posterior over untried policies: a q = 3 batch comes
    from BoTorch's qLogNEI, never from the fantasised greedy batch of the own-state kernel."""
    import bayesrl.policies.bo as bo

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the pooled kernel must not fantasise its batch")

    monkeypatch.setattr(bo, "_kriging_believer_batch", refuse)
    core = CartPoleCore(max_steps=50)
    problem = PolicySearchProblem(core, policy_for(core), episodes=7)
    fast = AcquisitionSettings(restarts=2, raw_samples=32, lbfgs_maxiter=30)
    settings = BOSettings(q=3, acq=fast, q_mc_samples=32)  # bbk_states=pooled, the default
    checkpoints = list(boa_bbk(problem, settings, np.random.default_rng(1)))
    assert [c.episodes for c in checkpoints] == list(range(1, 8))
    with pytest.raises(AssertionError, match="fantasise"):
        list(
            boa_bbk(problem, BOSettings(q=3, bbk_states="own", acq=fast), np.random.default_rng(1))
        )


def test_combined_runs_the_pooled_kernel_with_the_model_based_mean(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """mboa-bbk at the defaults: every fit pairs the pooled behaviour kernel with MBOA's
    model-based mean, α is the median heuristic's (α · median D_S = alpha), and the GP
    follows its data (posterior mean at the evaluated policies within 5% of the return
    range; a kernel that explained nothing would leave the mean's residuals)."""
    from bayesrl.models.return_gp import ModelBasedMean, PooledBehaviourKernel
    from bayesrl.policies.bo import mboa_bbk

    fitted = _recorded_fits(monkeypatch)
    core = CartPoleCore(max_steps=100)
    problem = PolicySearchProblem(core, policy_for(core), episodes=6)
    settings = BOSettings(initial_policies=3, rollouts=2)
    assert [c.episodes for c in mboa_bbk(problem, settings, np.random.default_rng(2))] == [
        1, 2, 3, 4, 5, 6
    ]  # fmt: skip
    assert len(fitted) == 3
    for model in fitted:
        kernel = model.covar_module.base_kernel
        assert isinstance(kernel, PooledBehaviourKernel)
        assert isinstance(model.mean_module, ModelBasedMean)
        assert float(kernel.alpha) * kernel.median_distance() == pytest.approx(settings.alpha)
        with torch.no_grad():
            mean = model.posterior(model.train_inputs[0]).mean.squeeze(-1)
        y = _observed_returns(model)
        assert (mean - y).abs().max() < 0.05 * (y.max() - y.min())


def test_q_1_is_the_sequential_search() -> None:
    core = OneShotCore()
    policy = LinearGaussianPolicy(n_features=1, action_dim=2, noise_std=1e-3, low=-1.0, high=1.0)
    problem = PolicySearchProblem(core, policy, episodes=5)
    settings = BOSettings(initial_policies=2, rho=4.0)
    default = [c.info for c in boa(problem, settings, np.random.default_rng(0))]
    explicit = BOSettings(initial_policies=2, rho=4.0, q=1, q_mc_samples=7)
    assert [c.info for c in boa(problem, explicit, np.random.default_rng(0))] == default


def test_q_below_1_is_rejected_with_its_value() -> None:
    from bayesrl.errors import ConfigError
    from bayesrl.experiments.base import apply_settings
    from bayesrl.experiments.registry import get_experiment

    config = get_experiment("policy-search").default_config()
    with pytest.raises(ConfigError, match="q must be a positive integer, got 0"):
        apply_settings(config, {"bo.q": 0})
    with pytest.raises(ValueError, match="got -2"):
        BOSettings(q=-2)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("initial_policies", 0),
        ("rho", -1.0),
        ("rollouts", 0),
        ("max_policies", 0),
        ("bbk_max_states", 0),
        ("bbk_states", "shared"),
    ],
)
def test_bad_bo_settings_name_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        BOSettings(**{field: value})


def test_linear_ard_is_the_thesis_kernel_without_an_output_scale(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The bicycle's kernel is Σ_i v_i θ_i θ′_i (sec. 5.3.6): the fitted GP's prior covariance
    is that sum with its fitted v, no scale s over it (s·v would be unidentifiable)."""
    fits = _recorded_fits(monkeypatch)
    core = OneShotCore()
    policy = LinearGaussianPolicy(n_features=1, action_dim=2, noise_std=1e-3, low=-1.0, high=1.0)
    problem = PolicySearchProblem(core, policy, episodes=5)
    list(
        boa(
            problem,
            BOSettings(initial_policies=4, se_kernel="linear-ard"),
            np.random.default_rng(1),
        )
    )
    model = fits[-1]
    x = model.train_inputs[0]
    v = model.covar_module.variances.detach()
    with torch.no_grad():
        k = model.covar_module(x).to_dense()
    torch.testing.assert_close(k, (x * v) @ x.T)
    assert not any("outputscale" in n for n, _ in model.named_parameters())


def test_mboa_gives_cma_es_its_evaluated_policies_as_starts(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """MBOA's acquisition (CMA-ES) is offered every policy evaluated so far, the GP's
    training inputs, as candidate starts, and under ``cma_start="best"`` returns a point
    scoring at least as well as the best of them (on cart-pole the random start chose
    below the best evaluated policy at 25 of 29 iterations; docs/decisions.md)."""
    import bayesrl.policies.bo as bo_module

    offered: list[tuple[np.ndarray, float, float]] = []
    real = bo_module.maximize_acquisition

    def recording(acq: Any, dim: int, settings: Any, rng: Any, **kwargs: Any) -> Any:
        theta, value = real(acq, dim, settings, rng, **kwargs)
        starts = kwargs["starts"]
        train = acq.model.train_inputs[0].numpy()
        np.testing.assert_array_equal(starts, train)
        with torch.no_grad():
            at_starts = acq(torch.as_tensor(starts)[:, None, :]).max()
        offered.append((starts, float(at_starts), value))
        return theta, value

    monkeypatch.setattr(bo_module, "maximize_acquisition", recording)
    core = CartPoleCore(max_steps=50)
    problem = PolicySearchProblem(core, policy_for(core), episodes=5)
    settings = BOSettings(
        initial_policies=2, rollouts=2, acq=AcquisitionSettings(raw_samples=16, cma_start="best")
    )
    list(mboa(problem, settings, np.random.default_rng(0)))
    assert [len(starts) for starts, _, _ in offered] == [2, 3, 4]
    for _, at_starts, value in offered:
        assert value >= at_starts


class NoisyOneShotCore(OneShotCore):
    """OneShotCore with Gaussian noise (sd 0.3) on the reward: one episode's η̂ is noisy."""

    def step(self, state: np.ndarray, action: Any, rng: np.random.Generator) -> StepResult:
        reward = smooth_return(np.asarray(action)) + 0.3 * rng.standard_normal(len(state))
        return StepResult(state, reward, np.ones(len(state), bool))


def _noisy_search(
    recommend: str, seed: int, episodes: int, initial: int, monkeypatch: pytest.MonkeyPatch
) -> tuple[list[Any], np.ndarray, np.ndarray, list[Any]]:
    """BOA on NoisyOneShotCore (``initial`` random policies first): checkpoints, evaluated θ,
    their returns and the fitted GPs."""
    fitted = _recorded_fits(monkeypatch)
    runs = _recorded_runs(monkeypatch)
    policy = LinearGaussianPolicy(n_features=1, action_dim=2, noise_std=1e-3, low=-1.0, high=1.0)
    problem = PolicySearchProblem(NoisyOneShotCore(), policy, episodes=episodes)
    fast = AcquisitionSettings(restarts=2, raw_samples=64, lbfgs_maxiter=30)
    settings = BOSettings(initial_policies=initial, rho=4.0, recommend=recommend, acq=fast)  # type: ignore[arg-type]
    checkpoints = list(boa(problem, settings, np.random.default_rng(seed)))
    monkeypatch.undo()
    thetas = np.vstack([batch for batch, _ in runs])
    returns = np.concatenate([out.mean_returns(problem.gamma) for _, out in runs])
    return checkpoints, thetas, returns, fitted


def _kept_theta(checkpoint: Any) -> np.ndarray:
    """θ of a checkpoint's controller on the one-shot core (action = θ, noise sd 1e-3)."""
    return np.asarray(checkpoint.controller(np.ones((1, 1)), np.random.default_rng(0)))[0]


def test_posterior_mean_recommendation_keeps_the_highest_gp_mean_and_leaves_the_search(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """recommend=posterior-mean evaluates the very policies observed does (the search is
    unchanged), counts every episode, and keeps the evaluated θ whose posterior mean under a
    GP fitted to all 10 returns (one fit more than observed makes) is highest."""
    seen, seen_thetas, seen_returns, seen_fits = _noisy_search("observed", 5, 10, 3, monkeypatch)
    mean, thetas, returns, fits = _noisy_search("posterior-mean", 5, 10, 3, monkeypatch)
    np.testing.assert_array_equal(thetas, seen_thetas)
    np.testing.assert_array_equal(returns, seen_returns)
    assert [c.episodes for c in mean] == [c.episodes for c in seen] == list(range(1, 11))
    assert len(fits) == len(seen_fits) + 1 == 10 - 3 + 1
    last = fits[-1]
    assert last.train_inputs[0].shape[0] == 10
    with torch.no_grad():
        mu = last.posterior(torch.as_tensor(thetas)).mean.squeeze(-1).numpy()
    assert mean[-1].info["incumbent_estimate"] == pytest.approx(mu.max())
    np.testing.assert_allclose(_kept_theta(mean[-1]), thetas[np.argmax(mu)], atol=1e-2)
    # observed keeps the highest single return, as before
    assert seen[-1].info["incumbent_estimate"] == returns.max()
    np.testing.assert_allclose(_kept_theta(seen[-1]), thetas[np.argmax(returns)], atol=1e-2)


@pytest.mark.parametrize("learner", [boa_bbk, mboa])
def test_posterior_mean_recommendation_with_the_behaviour_kernel_and_mboas_mean(
    learner: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Cart-pole, 5 episodes: the pooled behaviour kernel and MBOA's model-based mean give
    the posterior mean at the evaluated policies too; the kept estimate is its maximum under
    the last fit, which saw all 5 returns."""
    fitted = _recorded_fits(monkeypatch)
    core = CartPoleCore(max_steps=50)
    problem = PolicySearchProblem(core, policy_for(core), episodes=5)
    fast = AcquisitionSettings(restarts=2, raw_samples=32, lbfgs_maxiter=30, cma_generations=8)
    settings = BOSettings(rollouts=2, acq=fast, recommend="posterior-mean")
    checkpoints = list(learner(problem, settings, np.random.default_rng(1)))
    assert [c.episodes for c in checkpoints] == [1, 2, 3, 4, 5]
    assert len(fitted) == 5
    last = fitted[-1]
    x = last.train_inputs[0]
    assert x.shape[0] == 5
    with torch.no_grad():
        mu = last.posterior(x).mean.squeeze(-1)
    assert checkpoints[-1].info["incumbent_estimate"] == pytest.approx(float(mu.max()))


def test_recommend_rejects_an_unknown_rule_by_name() -> None:
    match = "recommend must be 'observed' or 'posterior-mean', got 'mean'"
    with pytest.raises(ValueError, match=match):
        BOSettings(recommend="mean")  # type: ignore[arg-type]
