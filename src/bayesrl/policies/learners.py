"""The contract between policy-search learners and the experiments that run them.

A *learner* is a generator function ``learner(problem, settings, rng)`` that consumes
episodes of experience on ``problem.core`` and yields a :class:`Checkpoint` whenever its
recommended policy may have changed: the number of episodes it has used so far, and a
controller that acts with the policy it would recommend now. Experiments evaluate the
controller of the latest checkpoint at fixed points of the episode axis, on fresh episodes
that are not counted as experience. Everything a learner does is reproducible from ``rng``.

A checkpoint may be evaluated after the learner has moved on, so its controller must not
see later learning: it snapshots (copies) whatever mutable state it acts from — weights,
parameter vectors, network parameters — at the time the checkpoint is yielded.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from bayesrl.envs.core import BatchedCore, Controller
from bayesrl.envs.rollout import Trajectories, rollout
from bayesrl.models.policy import Policy, parametric_controller
from bayesrl.utils import FloatArray, check_positive_int


@dataclass(frozen=True)
class PolicySearchProblem:
    """A policy-search task: the domain, the thesis's policy class on it, and the budget.

    Attributes:
        core: the batched simulation core.
        policy: the parametric policy class (search space [−1, 1]^policy.dim).
        episodes: total episodes of experience the learner may use.
        episodes_per_policy: episodes that evaluate one candidate (direct search, BO).
        horizon: maximum steps per episode.
        gamma: discount of the return being maximised.
    """

    core: BatchedCore
    policy: Policy
    episodes: int
    episodes_per_policy: int = 1
    horizon: int | None = None
    gamma: float = 1.0

    def __post_init__(self) -> None:
        check_positive_int("episodes", self.episodes)
        check_positive_int("episodes_per_policy", self.episodes_per_policy)
        if self.horizon is not None:
            check_positive_int("horizon", self.horizon)
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {self.gamma!r}")

    @property
    def max_steps(self) -> int:
        """The effective horizon: ``horizon`` or the core's episode cap."""
        return self.core.max_steps if self.horizon is None else self.horizon

    def run_policies(self, thetas: FloatArray, rng: np.random.Generator) -> Trajectories:
        """Roll out each θ for ``episodes_per_policy`` episodes (the experience of a search)."""
        return rollout(
            self.core, self.policy, thetas, self.episodes_per_policy, rng, self.max_steps
        )


@dataclass(frozen=True)
class Checkpoint:
    """A learner's state on the episode axis.

    Attributes:
        episodes: episodes of experience consumed so far.
        controller: acts with the policy the learner recommends after those episodes; a
            snapshot, unaffected by any learning after the checkpoint was yielded.
        info: optional scalars worth recording (e.g. the incumbent's estimated return).
    """

    episodes: int
    controller: Controller
    info: dict[str, float] | None = None


class Learner(Protocol):
    """``learner(problem, settings, rng)`` yields checkpoints until the budget is spent."""

    def __call__(
        self, problem: PolicySearchProblem, settings: Any, rng: np.random.Generator
    ) -> Iterator[Checkpoint]: ...


class Incumbent:
    """The best evaluated candidate so far (highest η̂) and the checkpoints it produces.

    Used by every learner that recommends its incumbent: direct search and BO. Feed it the
    candidates in evaluation order; it yields one checkpoint per candidate.
    """

    def __init__(self, problem: PolicySearchProblem) -> None:
        self.problem = problem
        self.theta: FloatArray = np.zeros(problem.policy.dim)
        self.value = -np.inf
        self.episodes = 0

    def observe(self, thetas: FloatArray, values: FloatArray) -> Iterator[Checkpoint]:
        for theta, value in zip(thetas, values, strict=True):
            self.episodes += self.problem.episodes_per_policy
            if value > self.value:
                self.theta, self.value = theta.copy(), float(value)
            controller = parametric_controller(self.problem.policy, self.theta, self.problem.core)
            yield Checkpoint(self.episodes, controller, {"incumbent_estimate": self.value})

    def keep(self, count: int, theta: FloatArray, estimate: float) -> Iterator[Checkpoint]:
        """Count ``count`` more evaluated candidates and recommend ``theta``, which the
        caller chose by its own rule (e.g. BO's highest posterior mean), its return estimated
        at ``estimate``; one checkpoint per candidate, as :meth:`observe` yields."""
        self.theta, self.value = np.array(theta, dtype=float), float(estimate)
        controller = parametric_controller(self.problem.policy, self.theta, self.problem.core)
        for _ in range(count):
            self.episodes += self.problem.episodes_per_policy
            yield Checkpoint(self.episodes, controller, {"incumbent_estimate": self.value})

    def remaining(self) -> int:
        """Candidates that still fit in the episode budget."""
        return (self.problem.episodes - self.episodes) // self.problem.episodes_per_policy
