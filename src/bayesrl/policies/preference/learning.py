"""The active preference learners of ch. 6: select a query, ask the expert, update; repeat.

:func:`preference_learning` runs Random, QBD or EBC (:mod:`~bayesrl.policies.preference.queries`)
against the PyMC posterior of :mod:`bayesrl.inference.preference`, through a
:class:`PreferenceDialogue` that holds the learner between two answers (so that a person can
answer too: :class:`~bayesrl.policies.preference.human.HumanExpert`);
:func:`pairwise_gp_learning` is the peer a user might reach for, BoTorch's ``PairwiseGP``
(probit preference likelihood, Chu & Ghahramani 2005) over policy parameters with the
analytic EUBO acquisition (Lin et al. 2022), asking the same expert about the same kind of
queries.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from bayesrl.inference.preference import PreferencePosterior, UpdateDiagnostics
from bayesrl.models.preference import TrajectoryPreferenceQuery
from bayesrl.policies.preference.domains import PreferenceDomain
from bayesrl.policies.preference.expert import AutomatedExpert
from bayesrl.policies.preference.queries import SELECTORS, QuerySettings, paired_queries
from bayesrl.utils import FloatArray, check_positive_int


@dataclass(frozen=True)
class PreferenceCheckpoint:
    """The learner after ``n_queries`` answered queries.

    Attributes:
        n_queries: queries answered so far.
        theta_map: the MAP policy (highest-energy posterior draw, sec. 6.4.1).
        theta_mean: the posterior-mean policy (None for ``pairwise-gp``).
        select_seconds, update_seconds: wall time of the last selection and update.
        diagnostics: the last posterior update's R-hat/ESS (None before the first).
        info: strategy-specific scalars of the last selection.
    """

    n_queries: int
    theta_map: FloatArray
    theta_mean: FloatArray | None
    select_seconds: float = 0.0
    update_seconds: float = 0.0
    diagnostics: UpdateDiagnostics | None = None
    info: dict[str, float] = field(default_factory=dict)


@dataclass
class PreferenceDialogue:
    """An active learner between two answers: its posterior, its data and the pending query.

    The loop of sec. 6.3 (select a TPQ, ask the expert, refit P(θ* | D)) split where the
    expert answers, so that an answer may arrive whenever it likes: :meth:`propose` selects
    the next query, :meth:`answer` takes the expert's response to it and refits.
    :func:`preference_learning` drives it with the automated expert, one call after the
    other; :class:`~bayesrl.policies.preference.human.HumanExpert` with a person's button
    clicks. Randomness is drawn from ``rng`` in the loop's order (selection, then the update),
    so a dialogue given the same answers in the same order reproduces its state.

    Args:
        domain: the chapter-6 benchmark.
        strategy: ``random``, ``qbd`` or ``ebc`` (:mod:`~bayesrl.policies.preference.queries`).
        settings: query selection, expert and sampler settings.
        rng: the learner's randomness (selection, banks, samplers' seeds).

    Attributes:
        posterior: the current P(θ* | D).
        queries, responses: D, the answered queries and their y (1: ξ_i preferred).
        checkpoint: the learner after the last answer (the prior before any).
        pending: the query proposed and not answered yet (None when there is none).
    """

    domain: PreferenceDomain
    strategy: Literal["random", "qbd", "ebc"]
    settings: QuerySettings
    rng: np.random.Generator
    posterior: PreferencePosterior = field(init=False)
    queries: list[TrajectoryPreferenceQuery] = field(init=False, default_factory=list)
    responses: list[int] = field(init=False, default_factory=list)
    checkpoint: PreferenceCheckpoint = field(init=False)
    pending: TrajectoryPreferenceQuery | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        if self.strategy not in SELECTORS:
            raise ValueError(
                f"strategy must be one of {', '.join(SELECTORS)}, got {self.strategy!r}"
            )
        self.settings.validate()
        self.posterior = PreferencePosterior(
            self.domain.bank_spec,
            self.settings.prior_mu,
            self.settings.prior_sigma,
            self.settings.sigma_r,
            self.settings.sampler,
            self.rng,
        )
        self.checkpoint = PreferenceCheckpoint(
            0, self.posterior.map_theta, self.posterior.mean_theta
        )
        self._select_seconds = 0.0
        self._info: dict[str, float] = {}

    def propose(self) -> TrajectoryPreferenceQuery:
        """The query to answer next: selected now, or the pending one if not answered yet."""
        if self.pending is None:
            t0 = time.perf_counter()
            self.pending, self._info = SELECTORS[self.strategy](
                self.domain, self.posterior, self.settings, self.rng
            )
            self._select_seconds = time.perf_counter() - t0
        return self.pending

    def answer(self, y: int | None) -> PreferenceCheckpoint:
        """Take the response to the pending query and refit P(θ* | D).

        ``y`` is 1 if ξ_i is preferred, 0 if ξ_j is, None if the expert cannot tell: the
        likelihood (eq. 6.1) has no outcome for a tie, so such a query is dropped, D and the
        posterior stay as they are and the next :meth:`propose` selects a new query.
        """
        if self.pending is None:
            raise RuntimeError("no query to answer: call propose() first")
        if y is not None and y not in (0, 1):
            raise ValueError(f"y must be 1 (ξ_i preferred), 0 (ξ_j preferred) or None, got {y!r}")
        query, self.pending = self.pending, None
        if y is None:
            return self.checkpoint
        t1 = time.perf_counter()
        self.queries.append(query)
        self.responses.append(int(y))
        diag = self.posterior.update(self.queries, np.asarray(self.responses))
        self.checkpoint = PreferenceCheckpoint(
            len(self.queries),
            self.posterior.map_theta,
            self.posterior.mean_theta,
            self._select_seconds,
            time.perf_counter() - t1,
            diag,
            self._info,
        )
        return self.checkpoint

    def state(self) -> dict[str, Any]:
        """The dialogue between two queries as plain picklable data (its rng's state, D, the
        last checkpoint and :meth:`PreferencePosterior.state`): :meth:`restore` on a dialogue
        of the same domain, strategy and settings goes on as this one would."""
        if self.pending is not None:
            raise RuntimeError("a query is pending: save the dialogue after its answer")
        return {
            "rng": self.rng.bit_generator.state,
            "queries": list(self.queries),
            "responses": list(self.responses),
            "checkpoint": self.checkpoint,
            "posterior": self.posterior.state(),
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Continue from a :meth:`state` (its rng's state is set into this dialogue's rng,
        which the posterior shares)."""
        if len(state["queries"]) != len(state["responses"]):
            raise ValueError(
                f"saved dialogue has {len(state['queries'])} queries but "
                f"{len(state['responses'])} responses"
            )
        self.posterior.restore(state["posterior"])
        self.queries, self.responses = list(state["queries"]), list(state["responses"])
        self.checkpoint, self.pending = state["checkpoint"], None
        self.rng.bit_generator.state = state["rng"]


def preference_learning(
    domain: PreferenceDomain,
    strategy: Literal["random", "qbd", "ebc"],
    settings: QuerySettings,
    n_queries: int,
    rng: np.random.Generator,
    progress: bool = False,
    dialogue: PreferenceDialogue | None = None,
) -> Iterator[PreferenceCheckpoint]:
    """Active policy learning from TPQs: select, ask the automated expert, update; repeat.

    Yields a checkpoint before the first query (the prior) and after each of the
    ``n_queries`` queries. ``dialogue`` continues a dialogue (e.g. one restored from
    :meth:`PreferenceDialogue.state`) after its current checkpoint, which is not yielded
    again: its answered queries count towards ``n_queries``.
    """
    fresh = dialogue is None
    if dialogue is None:
        dialogue = PreferenceDialogue(domain, strategy, settings, rng)
    elif dialogue.rng is not rng or dialogue.strategy != strategy:
        raise ValueError("dialogue must be a dialogue of this strategy on this rng")
    n_queries = check_positive_int("n_queries", n_queries)
    done = len(dialogue.queries)
    if done > n_queries:
        raise ValueError(
            f"the dialogue has {done} answered queries, more than n_queries={n_queries}"
        )
    expert = AutomatedExpert(domain, settings.sigma_r, settings.expert_sims)
    if fresh:
        yield dialogue.checkpoint
    steps = tqdm(
        range(done, n_queries),
        desc=strategy,
        leave=False,
        disable=not progress,
        initial=done,
        total=n_queries,
    )
    for _ in steps:
        query = dialogue.propose()  # 1. choose the TPQ
        y = expert.answer(query, rng)  # 2. ask the expert
        yield dialogue.answer(y)  # 3. refit P(θ* | D)


def pairwise_gp_learning(
    domain: PreferenceDomain,
    settings: QuerySettings,
    n_queries: int,
    rng: np.random.Generator,
    progress: bool = False,
) -> Iterator[PreferenceCheckpoint]:
    """The BoTorch peer: ``PairwiseGP`` utility over θ, next pair by analytic EUBO.

    Each query shows the expert K-step trajectories of two policies from a start state of
    P̂0 (as Random/QBD/EBC do); the answer is a comparison of the two θ; each step is
    :func:`pairwise_gp_step` (refit, recommend, next pair).
    """
    settings.validate()
    n_queries = check_positive_int("n_queries", n_queries)
    d = domain.policy.dim
    expert = AutomatedExpert(domain, settings.sigma_r, settings.expert_sims)
    xs: list[FloatArray] = []
    comparisons: list[list[int]] = []
    best = settings.prior_mu + settings.prior_sigma * rng.standard_normal(d)
    yield PreferenceCheckpoint(0, best.copy(), None)
    pair = settings.prior_mu + settings.prior_sigma * rng.standard_normal((2, d))
    for n in tqdm(range(1, n_queries + 1), desc="pairwise-gp", leave=False, disable=not progress):
        t0 = time.perf_counter()
        start = domain.start_sampler(1, rng)
        query = paired_queries(domain, start, pair[:1], pair[1:], rng)[0]
        y = expert.answer(query, rng)
        xs.extend(pair)
        i, j = len(xs) - 2, len(xs) - 1
        comparisons.append([i, j] if y == 1 else [j, i])
        step = pairwise_gp_step(np.stack(xs), np.array(comparisons), settings, rng)
        best, pair = step.best, step.next_pair
        update_seconds = time.perf_counter() - t0 - step.select_seconds
        yield PreferenceCheckpoint(
            n, np.array(best), None, step.select_seconds, update_seconds, None, {}
        )


@dataclass(frozen=True)
class PairwiseGPStep:
    """One query of the BoTorch peer: the recommended θ, the next pair and their timings."""

    best: FloatArray
    next_pair: FloatArray
    fit_seconds: float
    select_seconds: float


def pairwise_gp_step(
    xs: FloatArray,
    comparisons: NDArray[np.int64],
    settings: QuerySettings,
    rng: np.random.Generator,
) -> PairwiseGPStep:
    """Refit ``PairwiseGP`` on the compared θ ``xs`` and pick the next pair by analytic EUBO.

    ``comparisons`` rows are (winner, loser) indices into ``xs``. The GP (probit
    likelihood, Laplace approximation, inputs normalised to the prior's ±3σ box) is fitted
    by ``fit_gpytorch_mll`` on ``PairwiseLaplaceMarginalLogLikelihood``; the recommendation
    is the compared θ of highest posterior-mean utility; the next pair is the best of
    ``n_candidates`` pairs (the incumbent against prior draws, and random prior pairs) under
    ``AnalyticExpectedUtilityOfBestOption``. Used by :func:`pairwise_gp_learning` and timed
    against a QBD query by ``benchmarks/bench_preference.py``.
    """
    import torch
    from botorch.acquisition.preference import AnalyticExpectedUtilityOfBestOption
    from botorch.fit import fit_gpytorch_mll
    from botorch.models.pairwise_gp import PairwiseGP, PairwiseLaplaceMarginalLogLikelihood
    from botorch.models.transforms.input import Normalize
    from linear_operator.utils.warnings import NumericalWarning

    t0 = time.perf_counter()
    d = xs.shape[1]
    box = 3.0 * settings.prior_sigma
    bounds = torch.tensor([[settings.prior_mu - box] * d, [settings.prior_mu + box] * d])
    train_x = torch.tensor(xs, dtype=torch.float64)
    model = PairwiseGP(
        train_x,
        torch.tensor(comparisons, dtype=torch.long),
        input_transform=Normalize(d, bounds=bounds.double()),
    )
    # Near-singular Laplace Hessians get jitter: expected, silenced for this block only.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        fit_gpytorch_mll(PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model))
        with torch.no_grad():
            utility = model.posterior(train_x).mean.squeeze(-1).numpy()  # type: ignore[attr-defined]
        best = np.array(xs[int(np.argmax(utility))])
        t1 = time.perf_counter()
        # Next pair: the incumbent against fresh prior draws, and random prior pairs.
        c = settings.n_candidates
        cand = settings.prior_mu + settings.prior_sigma * rng.standard_normal((c, 2, d))
        cand[: c // 2, 0] = best
        acq = AnalyticExpectedUtilityOfBestOption(pref_model=model)
        with torch.no_grad():
            values = acq(torch.tensor(cand, dtype=torch.float64)).numpy()
    return PairwiseGPStep(best, cand[int(np.argmax(values))], t1 - t0, time.perf_counter() - t1)
