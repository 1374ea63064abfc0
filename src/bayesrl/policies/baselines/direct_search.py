"""Model-free direct policy search in the box [−1, 1]^d: random search and CMA-ES.

Both evaluate each candidate θ for ``problem.episodes_per_policy`` episodes and recommend
the incumbent, the candidate with the highest estimated return η̂(θ) so far. Candidates of
one batch (a CMA-ES generation) are simulated together; the checkpoints still advance one
candidate at a time, so the recommendation at x episodes uses only the first x episodes.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cma
import numpy as np

from bayesrl.policies.learners import Checkpoint, Incumbent, PolicySearchProblem


@dataclass(frozen=True)
class RandomSearchSettings:
    """Settings of :func:`random_search`."""

    batch: int = 32
    """Candidates simulated together (speed only: results do not depend on it)."""


@dataclass(frozen=True)
class CMAESSettings:
    """Settings of :func:`cma_es` (pycma's defaults where not listed)."""

    sigma0: float = 0.5
    """Initial step size of the search distribution, in units of the box [−1, 1]."""
    popsize: int = 0
    """Candidates per generation; 0 uses pycma's default 4 + ⌊3 ln d⌋."""


def random_search(
    problem: PolicySearchProblem, settings: RandomSearchSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """Uniform random policies θ ~ U[−1, 1]^d, keeping the best so far.

    The simplest global search of the thesis's policy space; a floor every method should
    beat (ch. 5's random-exploration argument).
    """
    incumbent = Incumbent(problem)
    while (n := min(settings.batch, incumbent.remaining())) > 0:
        thetas = rng.uniform(-1.0, 1.0, size=(n, problem.policy.dim))
        values = problem.run_policies(thetas, rng).mean_returns(problem.gamma)
        yield from incumbent.observe(thetas, values)


def cma_es(
    problem: PolicySearchProblem, settings: CMAESSettings, rng: np.random.Generator
) -> Iterator[Checkpoint]:
    """CMA-ES (Hansen 2006) with pycma on θ ∈ [−1, 1]^d, started at the box centre.

    pycma minimises, so it is told −η̂(θ). Bounds are pycma's own boundary handling; its
    internal randomness is seeded from ``rng``.
    """
    dim = problem.policy.dim
    options = {
        "bounds": [-1.0, 1.0],
        "seed": int(rng.integers(1, 2**31 - 1)),
        "verbose": -9,
        "verb_disp": 0,
        "verb_log": 0,
    }
    if settings.popsize > 0:
        options["popsize"] = settings.popsize
    strategy = cma.CMAEvolutionStrategy(np.zeros(dim), settings.sigma0, options)
    incumbent = Incumbent(problem)
    while (room := incumbent.remaining()) > 0:
        candidates = np.asarray(strategy.ask())
        values = problem.run_policies(candidates[:room], rng).mean_returns(problem.gamma)
        yield from incumbent.observe(candidates[:room], values)
        if room < len(candidates):
            break
        strategy.tell(list(candidates), list(-values))
