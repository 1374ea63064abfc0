"""The chapter-6 benchmarks (sec. 6.4.1) and how a learned policy is scored on them.

Each domain that is a preference benchmark says so in its core's
:attr:`~bayesrl.envs.core.BatchedCore.preference_task` (constructor arguments, K, horizon,
the target behaviour), :attr:`~bayesrl.envs.core.BatchedCore.kernel_actions` (the real
vector of each action in the state-action kernel) and
:meth:`~bayesrl.envs.core.BatchedCore.query_starts` (P̂0); :func:`make_domain` builds a
:class:`PreferenceDomain` from them. The expert's target is the domain's reference
controller, or a policy of the learner's class where the task gives its θ*
(:attr:`~bayesrl.envs.core.PreferenceTask.target_theta`: cart-pole).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bayesrl.envs import ENVIRONMENTS, make_core
from bayesrl.envs.core import BatchedCore, Controller, PreferenceTask
from bayesrl.envs.rollout import evaluate, rollout
from bayesrl.inference.preference_bank import BankSpec
from bayesrl.models.policy import SoftmaxPolicy, parametric_controller, policy_for
from bayesrl.models.preference import (
    PRIOR_MU,
    PRIOR_SIGMA,
    StateActionKernel,
    state_action_distance,
)
from bayesrl.utils import FloatArray, check_positive_int

StartSampler = Callable[[int, np.random.Generator], FloatArray]

#: The chapter-6 benchmarks: short name -> (registered id, the domain's chapter-6 variant).
DOMAINS: dict[str, tuple[str, PreferenceTask]] = {
    core.name: (env_id, core.preference_task)
    for env_id, (_, core) in ENVIRONMENTS.items()
    if core.preference_task is not None
}


@dataclass(frozen=True)
class PreferenceDomain:
    """A built domain: simulator, the learner's policy class, P̂0, K, target and horizon."""

    name: str
    core: BatchedCore
    policy: SoftmaxPolicy
    action_table: FloatArray
    start_sampler: StartSampler
    K: int
    horizon: int
    target: Controller
    kernel: StateActionKernel = state_action_distance

    @property
    def bank_spec(self) -> BankSpec:
        return BankSpec(self.core, self.policy, self.action_table, self.K, self.kernel)


def make_domain(name: str, K: int = 0, horizon: int = 0) -> PreferenceDomain:
    """The chapter-6 domain ``name`` (:data:`DOMAINS`); ``K``/``horizon`` 0 keep its defaults.

    >>> domain = make_domain("mountain-car")
    >>> domain.K, domain.policy.dim, domain.horizon
    (10, 16, 400)
    """
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r}; expected one of {', '.join(DOMAINS)}")
    env_id, task = DOMAINS[name]
    k = task.K if K == 0 else check_positive_int("K", K)
    h = task.horizon if horizon == 0 else check_positive_int("horizon", horizon)
    core = make_core(env_id, **task.kwargs)
    policy = policy_for(core)
    if not isinstance(policy, SoftmaxPolicy) or core.kernel_actions is None:
        raise ValueError(
            f"{type(core).__name__} declares a preference_task but needs discrete actions "
            f"(a softmax policy) and kernel_actions to be a preference benchmark"
        )
    return PreferenceDomain(
        name=name,
        core=core,
        policy=policy,
        action_table=core.kernel_actions,
        start_sampler=core.query_starts,
        K=k,
        horizon=h,
        target=(
            core.reference_controller()
            if task.target_theta is None
            else parametric_controller(policy, task.target_theta(core), core)
        ),
    )


def evaluate_policy(
    domain: PreferenceDomain, theta: FloatArray, n_episodes: int, rng: np.random.Generator
) -> float:
    """Expected return of π_θ in the true task (evaluation only, sec. 6.4.1)."""
    controller = parametric_controller(domain.policy, theta, domain.core)
    return evaluate(domain.core, controller, n_episodes, rng, domain.horizon)


def target_return(domain: PreferenceDomain, n_episodes: int, rng: np.random.Generator) -> float:
    """Mean return of the expert's target controller from the task's own P0."""
    return evaluate(domain.core, domain.target, n_episodes, rng, domain.horizon)


def random_policy_return(
    domain: PreferenceDomain,
    n_policies: int,
    rng: np.random.Generator,
    prior_mu: float = PRIOR_MU,
    prior_sigma: float = PRIOR_SIGMA,
) -> float:
    """Mean return of policies drawn from the prior, one episode each."""
    thetas = prior_mu + prior_sigma * rng.standard_normal((n_policies, domain.policy.dim))
    return float(
        rollout(domain.core, domain.policy, thetas, 1, rng, domain.horizon).returns().mean()
    )


def policy_distance(
    policy: SoftmaxPolicy, thetas: FloatArray, reference: FloatArray, phi: FloatArray
) -> float:
    """Mean total-variation distance between π_θ and π_ref over states with features ``phi``.

    Averaged over the rows of ``thetas`` (a posterior sample) and the states: 0 when every
    draw acts like the reference everywhere, at most 1.
    """
    p = policy.probs(np.atleast_2d(thetas)[:, None], phi[None])[..., 0, :]
    p_ref = policy.probs(np.asarray(reference)[None], phi)[..., 0, :]
    return float(0.5 * np.abs(p - p_ref[None]).sum(axis=-1).mean())
