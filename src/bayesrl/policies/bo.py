"""BOA and MBOA: Bayesian optimisation of policy parameters (thesis algorithms 10 and 11).

Each iteration: fit the return GP to every (θ_i, η̂(θ_i), ξ_i) so far, choose
θ_{n+1} = argmax_θ E[I(θ)] (maximum expected improvement, eq. 5.1, BoTorch's analytic
``ExpectedImprovement`` or ``LogExpectedImprovement``) over [−1, 1]^d, run π_θ for
``episodes_per_policy`` episodes, append. MBOA (algorithm 11) refits the linear domain
models on all trajectories and recomputes the model-based mean and β first.

With ``q`` > 1 (ours, for parallel policy evaluation) each iteration proposes q policies,
rolled out together (one batched roll-out of the q policies in the cell's process: cells
are the runner's unit of parallelism). Parameter kernels (SE, ARD-linear, with or without
MBOA's mean) give a joint posterior over untried policies and use BoTorch's
``qLogNoisyExpectedImprovement``, and so does the behaviour kernel over pooled states
(``bbk_states=pooled``). The importance-sampled behaviour kernel (``bbk_states=own``) has no
covariance between two untried policies, so its batch is chosen greedily, q = 1 log EI at a
time, each chosen θ fantasised before the next: its return believed at the posterior mean
(the "kriging believer") and its trajectories taken to be those of the behaviourally
nearest evaluated policy with the actions redrawn from π_θ (docs/decisions.md).

The recommended policy is the incumbent, the evaluated θ with the highest η̂ — the
thesis's η_max point that expected improvement is measured against — or, under
``recommend="posterior-mean"`` (ours), the evaluated θ with the highest posterior mean.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from botorch.acquisition import (
    ExpectedImprovement,
    LogExpectedImprovement,
    qLogNoisyExpectedImprovement,
)
from botorch.models import SingleTaskGP
from botorch.sampling import SobolQMCNormalSampler
from gpytorch.constraints import Interval
from gpytorch.kernels import Kernel, ScaleKernel

from bayesrl.envs.rollout import Trajectories
from bayesrl.inference.acquisition import (
    AcquisitionSettings,
    maximize_acquisition,
    maximize_batch_acquisition,
)
from bayesrl.inference.linear_dynamics import fit_linear_dynamics, model_returns
from bayesrl.inference.return_gp import fit_return_gp
from bayesrl.models.divergence import new_policy_divergence
from bayesrl.models.linear_dynamics import LinearDynamicsModel
from bayesrl.models.policy import Policy
from bayesrl.models.return_gp import (
    ARDLinearKernel,
    BehaviourKernel,
    ModelBasedMean,
    PooledBehaviourKernel,
    return_gp,
    squared_exponential_kernel,
)
from bayesrl.models.trajectory_bank import TrajectoryBank
from bayesrl.policies.learners import Checkpoint, Incumbent, PolicySearchProblem
from bayesrl.utils import check_positive_int

KernelName = Literal["se", "se-ard", "bbk", "linear-ard"]


@dataclass(frozen=True)
class BOSettings:
    """Settings of the BO policy searches (BOA, MBOA and their behaviour-kernel variants)."""

    initial_policies: int = 1
    """Uniformly random policies evaluated before the first GP fit (20 on the bicycle)."""
    rho: float = 1.0
    """ρ of the squared-exponential kernel, eq. 5.3 (fixed, tuned per domain in the thesis)."""
    alpha: float = 1.0
    """α of the behaviour kernel exp(−αD) (thesis: 1), or c of α = c / median D̂.

    The second reading holds under ``alpha_mode`` median or fitted."""
    alpha_mode: Literal["fixed", "median", "fitted"] = "median"
    """How the behaviour kernel's α is set at each refit: fixed, median (ours) or fitted.

    fixed: α = ``alpha``, the thesis's choice. median (the default): α = ``alpha`` / median
    D̂ over the observed pairs (the median heuristic). fitted: maximum marginal likelihood
    with the output scale and noise, started at median; it drives α to either end on flat
    or smooth data (docs/decisions.md). D̂ grows with the horizon and the policy's
    determinism, so a fixed α that suits one domain can make the kernel ≈ 0 off the
    diagonal in another."""
    bbk_gram: Literal["importance", "own"] = "importance"
    """bbk_states=own: estimator between two evaluated policies, importance (ours) or own.

    importance (the default): the candidates' importance-sampled estimator, symmetrised.
    own: each KL from its own trajectories, the thesis's formula; with one episode per
    policy it makes the predictive variance negative at most candidates. See
    :class:`~bayesrl.models.return_gp.BehaviourKernel` and docs/decisions.md."""
    bbk_divergence: Literal["rao-blackwell", "log-ratio"] = "rao-blackwell"
    """bbk_states=own: estimator of the KLs in D̂, rao-blackwell (ours) or log-ratio.

    log-ratio: the thesis's importance-sampled log-ratios of whole trajectories (sec. 5.2.2).
    rao-blackwell (the default): the same importance weights, each trajectory's log-ratio
    replaced by its per-state KL sum, Σ_t KL(π_θ ‖ π_j)(s_t); non-negative, smooth at the
    evaluated policies and of lower variance, so L-BFGS-B does not crawl along the
    log-ratio's kinks (62 acquisition calls instead of 1889 on mountain car, n = 100). See
    :func:`~bayesrl.models.divergence.new_policy_kl` and docs/decisions.md."""
    bbk_states: Literal["own", "pooled"] = "pooled"
    """Whose states the behaviour kernel's KLs are taken over: pooled (ours) or own (the thesis).

    pooled (the default): both KLs over one sample of the states the bank's trajectories
    visited, which makes the kernel an exponential kernel on the policies' action
    distributions there: positive definite for tried and untried policies alike, so no
    projection or shrinkage, and a joint posterior for q > 1. own: each KL over the
    trajectories of its first policy, importance-sampled for a policy never run (sec. 5.2.2;
    ``bbk_gram`` and ``bbk_divergence`` choose its estimators). See
    :class:`~bayesrl.models.return_gp.PooledBehaviourKernel` and docs/decisions.md."""
    bbk_max_states: int = 1024
    """bbk_states=pooled: the most visited states the KLs are summed over (a seeded sample)."""
    se_kernel: Literal["se", "se-ard", "linear-ard"] = "se"
    """Kernel of BOA/MBOA: se (fixed ρ), se-ard (fitted lengthscales), linear-ard (bicycle).

    linear-ard is the thesis's Σ_i v_i θ_i θ′_i with no output scale over it: a scale s
    would make only the products s·v_i identifiable, and maximum likelihood along that
    ridge took up to 2,500 L-BFGS steps per fit (docs/decisions.md)."""
    acquisition: Literal["ei", "logei"] = "logei"
    """Expected improvement (eq. 5.1), analytic (ei) or its logarithm (logei).

    logei has the same maximiser, without the vanishing gradients of ei far from the
    incumbent."""
    rollouts: int = 10
    """N, roll-outs of π_θ in the learned models per model-based mean value (eq. 5.2)."""
    model_features: Literal["poor", "hand"] = "poor"
    """Features of the learned linear models (eq. 5.4): generic, or hand-constructed."""
    max_policies: int = 150
    """Policies evaluated before the search stops and keeps its incumbent (ours).

    A GP fit costs O(n³) and the behaviour kernel O(n·E·T) per evaluation; the thesis's BO
    curves settle within a few hundred episodes."""
    recommend: Literal["observed", "posterior-mean"] = "observed"
    """The policy kept and recommended: the evaluated θ of highest η̂ or of highest GP mean.

    observed (the default): the highest η̂, the thesis's η_max. posterior-mean (ours): the
    highest posterior mean of the GP fitted to every evaluation, among the evaluated
    policies. With one noisy episode per policy, the highest of many near-equal η̂ is the
    luckiest episode more than the best policy (the winner's curse); the posterior mean
    weighs each episode against its neighbours' through the kernel and the fitted noise. The
    search is unchanged (expected improvement still improves on the highest η̂); each pick
    is made at the next refit, and once after the last evaluation (one more fit)."""
    q: int = 1
    """Policies proposed per BO iteration and rolled out together (ours; thesis: 1).

    q > 1: qLogNEI over a joint q-batch for the parameter kernels (SE, ARD-linear, MBOA's
    mean) and the pooled behaviour kernel; for the importance-sampled behaviour kernel,
    greedy q = 1 log EI with each pick fantasised (its return believed at the posterior mean,
    its trajectories the nearest evaluated policy's states with actions redrawn). The q
    policies of an iteration are one batched roll-out."""
    q_mc_samples: int = 128
    """Quasi-Monte-Carlo samples of qLogNEI (q > 1 with a kernel that has a joint posterior)."""
    acq: AcquisitionSettings = field(default_factory=AcquisitionSettings)
    """How expected improvement is maximised."""

    def __post_init__(self) -> None:
        check_positive_int("initial_policies", self.initial_policies)
        if self.bbk_divergence not in ("rao-blackwell", "log-ratio"):
            raise ValueError(
                f"bbk_divergence must be 'rao-blackwell' or 'log-ratio', got "
                f"{self.bbk_divergence!r}"
            )
        if self.bbk_gram not in ("importance", "own"):
            raise ValueError(f"bbk_gram must be 'importance' or 'own', got {self.bbk_gram!r}")
        if self.bbk_states not in ("own", "pooled"):
            raise ValueError(f"bbk_states must be 'own' or 'pooled', got {self.bbk_states!r}")
        if self.recommend not in ("observed", "posterior-mean"):
            raise ValueError(
                f"recommend must be 'observed' or 'posterior-mean', got {self.recommend!r}"
            )
        if self.alpha_mode not in ("fixed", "median", "fitted"):
            raise ValueError(
                f"alpha_mode must be 'fixed', 'median' or 'fitted', got {self.alpha_mode!r}"
            )
        for name in ("rho", "alpha"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("rollouts", "max_policies", "q", "q_mc_samples", "bbk_max_states"):
            check_positive_int(name, getattr(self, name))


def _parameter_kernel(name: str, dim: int, rho: float) -> Kernel:
    if name == "se":
        return squared_exponential_kernel(dim, rho)
    if name == "se-ard":
        return squared_exponential_kernel(dim, None)
    if name == "linear-ard":
        return ARDLinearKernel(dim)
    raise ValueError(f"unknown kernel {name!r}")


def behaviour_kernel_for(
    policy: Policy, bank: TrajectoryBank, settings: BOSettings
) -> BehaviourKernel | PooledBehaviourKernel:
    """The behaviour kernel over ``bank`` (``settings.bbk_states``) with α set by
    ``settings.alpha_mode``."""
    kernel: BehaviourKernel | PooledBehaviourKernel
    if settings.bbk_states == "pooled":
        kernel = PooledBehaviourKernel(
            policy,
            bank,
            settings.alpha,
            fit_alpha=settings.alpha_mode == "fitted",
            max_states=settings.bbk_max_states,
        )
    else:
        kernel = BehaviourKernel(
            policy,
            bank,
            settings.alpha,
            fit_alpha=settings.alpha_mode == "fitted",
            gram_estimator=settings.bbk_gram,
            divergence=settings.bbk_divergence,
        )
    if settings.alpha_mode != "fixed":
        median = kernel.median_distance()
        if median > 0:  # NaN (one policy) or 0 (identical behaviour): keep α = alpha
            start = settings.alpha / median
            if settings.alpha_mode == "fitted":
                # Six decades around the median heuristic keep α finite while it is fitted.
                kernel.register_constraint("raw_alpha", Interval(start * 1e-3, start * 1e3))
            kernel.alpha = start
    return kernel


def bayesian_optimisation(
    problem: PolicySearchProblem,
    settings: BOSettings,
    rng: np.random.Generator,
    behaviour_kernel: bool,
    model_based: bool,
) -> Iterator[Checkpoint]:
    """The BO policy search of algorithm 10 (``model_based=False``) or 11 (``True``).

    Args:
        problem: domain, policy class and episode budget.
        settings: kernel, mean, acquisition and optimiser settings.
        rng: every random draw (initial policies, episodes, optimiser starts, roll-outs,
            and, through a spawned child, the seeds of the GP fits' restarts).
        behaviour_kernel: use the behaviour-based kernel instead of ``settings.se_kernel``.
        model_based: use MBOA's model-based mean β·m(θ) instead of the zero mean.

    Yields:
        A checkpoint after each evaluated policy; ``info`` holds the incumbent's η̂ and,
        for MBOA, β.
    """
    dim = problem.policy.dim
    incumbent = Incumbent(problem)
    count = min(settings.initial_policies, incumbent.remaining())
    thetas = rng.uniform(-1.0, 1.0, size=(count, dim))
    trajectories = [problem.run_policies(thetas, rng)]
    values = trajectories[0].mean_returns(problem.gamma)
    observed = settings.recommend == "observed"
    if observed:
        yield from incumbent.observe(thetas, values)
    pending = 0 if observed else count  # evaluated policies not yet counted by ``incumbent``
    bank = TrajectoryBank.from_trajectories(trajectories[0], problem.core.features)
    # Seeds of the GP fits' random restarts (torch draws, see fit_return_gp). A spawned child
    # leaves ``rng``'s own stream untouched: every other draw is as before.
    fit_seeds = rng.spawn(1)[0]
    # (record, row) behind each evaluated policy, in bank order (fantasies copy their states).
    sources: list[tuple[Trajectories, int]] = [(trajectories[0], i) for i in range(count)]

    def fit() -> tuple[SingleTaskGP, ModelBasedMean | None]:
        """The return GP (and MBOA's mean) fitted to every evaluated policy."""
        train_x = torch.as_tensor(thetas, dtype=torch.float64)
        train_y = torch.as_tensor(values, dtype=torch.float64)[:, None]
        if behaviour_kernel:
            kernel: Kernel = ScaleKernel(behaviour_kernel_for(problem.policy, bank, settings))
        else:
            kernel = _parameter_kernel(settings.se_kernel, dim, settings.rho)
        mean = None
        if model_based:
            dynamics = fit_linear_dynamics(
                trajectories,
                problem.core,
                settings.model_features,
                env_action=problem.policy.env_action,
            )
            # One seed per iteration: common random numbers make m(θ) a function of θ.
            seed = int(rng.integers(2**31 - 1))

            def simulated(
                batch: np.ndarray, dynamics: LinearDynamicsModel = dynamics, seed: int = seed
            ) -> np.ndarray:
                return model_returns(
                    dynamics,
                    problem.core,
                    problem.policy,
                    batch,
                    settings.rollouts,
                    problem.max_steps,
                    seed,
                    problem.gamma,
                )

            mean = ModelBasedMean(simulated)
        model = fit_return_gp(
            return_gp(train_x, train_y, kernel, mean), seed=int(fit_seeds.integers(2**63 - 1))
        )
        return model, mean

    def recommended(
        model: SingleTaskGP, count: int, info: dict[str, float]
    ) -> Iterator[Checkpoint]:
        """Checkpoints of ``count`` evaluated policies, recommending the evaluated θ of
        highest posterior mean under ``model``."""
        with torch.no_grad():
            mu = model.posterior(torch.as_tensor(thetas, dtype=torch.float64)).mean.reshape(-1)
        best = int(torch.argmax(mu))
        for checkpoint in incumbent.keep(count, thetas[best], float(mu[best])):
            yield Checkpoint(
                checkpoint.episodes, checkpoint.controller, {**(checkpoint.info or {}), **info}
            )

    while incumbent.remaining() > pending and len(thetas) < settings.max_policies:
        model, mean = fit()
        beta = mean.beta if mean is not None else None
        info = {"beta": beta} if beta is not None else {}
        if pending:
            yield from recommended(model, pending, info)
            pending = 0
        count = min(settings.q, incumbent.remaining(), settings.max_policies - len(thetas))
        if count == 1:
            best = float(values.max())
            acq = _expected_improvement(settings)(model, best_f=best)
            theta, _ = maximize_acquisition(
                acq, dim, settings.acq, rng, differentiable=not model_based, starts=thetas
            )
            batch = theta[None]
        elif behaviour_kernel and settings.bbk_states == "own":
            # The importance-sampled kernel has no covariance between two untried policies.
            batch = _kriging_believer_batch(
                problem, settings, rng, fit_seeds, model, mean, thetas, values, bank, sources, count
            )
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(rng.integers(2**31 - 1)))
                sampler = SobolQMCNormalSampler(
                    torch.Size([settings.q_mc_samples]), seed=int(rng.integers(2**31 - 1))
                )
                q_acq = qLogNoisyExpectedImprovement(
                    model,
                    X_baseline=torch.as_tensor(thetas, dtype=torch.float64),
                    sampler=sampler,
                    prune_baseline=False,
                )
            batch, _ = maximize_batch_acquisition(
                q_acq, dim, count, settings.acq, rng, differentiable=not model_based
            )
        new = problem.run_policies(batch, rng)
        value = new.mean_returns(problem.gamma)
        thetas = np.vstack([thetas, batch])
        values = np.concatenate([values, value])
        trajectories.append(new)
        sources.extend((new, i) for i in range(len(batch)))
        bank.append(new, problem.core.features)
        if not observed:
            pending = len(batch)
            continue
        for checkpoint in incumbent.observe(batch, value):
            yield Checkpoint(
                checkpoint.episodes, checkpoint.controller, {**(checkpoint.info or {}), **info}
            )
    if pending:  # recommend among every evaluated policy, the last included
        model, mean = fit()
        yield from recommended(model, pending, {"beta": mean.beta} if mean is not None else {})


def _expected_improvement(
    settings: BOSettings,
) -> type[LogExpectedImprovement] | type[ExpectedImprovement]:
    return LogExpectedImprovement if settings.acquisition == "logei" else ExpectedImprovement


def _kriging_believer_batch(
    problem: PolicySearchProblem,
    settings: BOSettings,
    rng: np.random.Generator,
    fit_seeds: np.random.Generator,
    model: SingleTaskGP,
    mean: ModelBasedMean | None,
    thetas: np.ndarray,
    values: np.ndarray,
    bank: TrajectoryBank,
    sources: list[tuple[Trajectories, int]],
    count: int,
) -> np.ndarray:
    """``count`` policies for the behaviour kernel, chosen greedily with fantasies.

    Each pick maximises q = 1 (log) EI; before the next, the GP is refitted with the pick
    fantasised: its return believed at the posterior mean (kriging believer), its
    trajectories those of the evaluated policy nearest in D̂ with the actions redrawn from
    π_θ (the kernel compares a new θ with a policy through that policy's trajectories, and a
    pick has none). The fantasies live in a copy of the bank, dropped afterwards.
    """
    dim = problem.policy.dim
    fantasy_bank = copy.deepcopy(bank)
    x, y = thetas, values
    chosen: list[np.ndarray] = []
    for j in range(count):
        if j > 0:
            kernel = ScaleKernel(behaviour_kernel_for(problem.policy, fantasy_bank, settings))
            gp = return_gp(
                torch.as_tensor(x, dtype=torch.float64),
                torch.as_tensor(y, dtype=torch.float64)[:, None],
                kernel,
                mean,
            )
            model = fit_return_gp(gp, seed=int(fit_seeds.integers(2**63 - 1)))
        acq = _expected_improvement(settings)(model, best_f=float(y.max()))
        theta, _ = maximize_acquisition(
            acq, dim, settings.acq, rng, differentiable=mean is None, starts=x
        )
        chosen.append(theta)
        if j + 1 == count:
            break
        tensor = torch.as_tensor(theta[None], dtype=torch.float64)
        with torch.no_grad():
            believed = float(model.posterior(tensor).mean.reshape(-1)[0])
            nearest = int(new_policy_divergence(problem.policy, tensor, bank)[0].argmin())
        record, row = sources[nearest]
        fantasy_bank.append(
            _fantasy_episodes(problem, record, row, theta, rng), problem.core.features
        )
        x = np.vstack([x, theta[None]])
        y = np.append(y, believed)
    return np.stack(chosen)


def _fantasy_episodes(
    problem: PolicySearchProblem,
    record: Trajectories,
    row: int,
    theta: np.ndarray,
    rng: np.random.Generator,
) -> Trajectories:
    """The episodes of ``record``'s policy ``row`` with their actions redrawn from π_θ."""
    select = record.theta_index == row
    observations, mask = record.observations[select], record.mask[select]
    phi = np.asarray(problem.core.features(observations[:, :-1]), dtype=np.float64)
    actions = problem.policy.sample(theta, phi, rng)
    log_probs = np.where(mask, problem.policy.log_prob(theta, phi, actions), 0.0)
    return Trajectories(
        observations=observations,
        actions=actions,
        rewards=record.rewards[select],
        log_probs=log_probs,
        mask=mask,
        terminated=record.terminated[select],
        theta=theta[None],
        theta_index=np.zeros(int(select.sum()), dtype=np.int64),
    )


def boa(
    problem: PolicySearchProblem, settings: BOSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """BOA (algorithm 10) with the parameter kernel ``settings.se_kernel`` and zero mean."""
    return bayesian_optimisation(problem, settings, rng, behaviour_kernel=False, model_based=False)


def boa_bbk(
    problem: PolicySearchProblem, settings: BOSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """BOA (algorithm 10) with the behaviour-based kernel (sec. 5.2.1) and zero mean."""
    return bayesian_optimisation(problem, settings, rng, behaviour_kernel=True, model_based=False)


def mboa(
    problem: PolicySearchProblem, settings: BOSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """MBOA (algorithm 11): model-based mean β·m(θ), parameter kernel."""
    return bayesian_optimisation(problem, settings, rng, behaviour_kernel=False, model_based=True)


def mboa_hand(
    problem: PolicySearchProblem, settings: BOSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """MBOA with the hand-constructed model features (mountain car, fig. 5.4(e))."""
    hand = dataclasses.replace(settings, model_features="hand")
    return bayesian_optimisation(problem, hand, rng, behaviour_kernel=False, model_based=True)


def mboa_bbk(
    problem: PolicySearchProblem, settings: BOSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """ "Combined" (fig. 5.4(e)): MBOA's model-based mean with the behaviour-based kernel."""
    return bayesian_optimisation(problem, settings, rng, behaviour_kernel=True, model_based=True)
