"""Active policy learning from trajectory preference queries (thesis ch. 6, figs. 6.1–6.2).

Each strategy asks the same automated expert ``n_queries`` trajectory preference queries on
one domain. Every ``eval_every`` queries the MAP policy (the highest-energy posterior draw;
for ``pairwise-gp`` the compared policy of highest posterior utility) is run for
``eval_episodes`` fresh episodes of the true task; their mean return is the curve's value.
The learner never sees a reward: returns are for evaluation only.

Algorithm names may carry a domain, ``ebc@acrobot``, which overrides ``env`` for that
cell; a thesis figure with two panels is one run (``bayesrl reproduce fig6.1``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np

from bayesrl.errors import ConfigError
from bayesrl.experiments.base import (
    CellResult,
    CellState,
    Experiment,
    Figure,
    in_range,
    positive_int,
)
from bayesrl.experiments.claims import Check, Claim, Improvement, at, final, metric, normalised
from bayesrl.inference.preference import SamplerSettings
from bayesrl.models.preference import PRIOR_SIGMA
from bayesrl.policies.preference.domains import (
    DOMAINS,
    evaluate_policy,
    make_domain,
    random_policy_return,
    target_return,
)
from bayesrl.policies.preference.learning import (
    PreferenceCheckpoint,
    PreferenceDialogue,
    pairwise_gp_learning,
    preference_learning,
)
from bayesrl.policies.preference.queries import QuerySettings
from bayesrl.utils import check_integer

EnvName = Literal["mountain-car", "acrobot", "cartpole", "bicycle"]
Strategy = Literal["random", "qbd", "ebc"]
BASE_ALGORITHMS = {
    "random": "Random: start state from P̂0, two policies i.i.d. from the prior (sec. 6.4.1)",
    "qbd": "query by disagreement: posterior pairs until g > t, Φ(t/σ_r) = 0.95 (sec. 6.3.1)",
    "ebc": "expected belief change: best of n_candidates posterior-pair queries (sec. 6.3.2)",
    "pairwise-gp": "BoTorch PairwiseGP (probit, Laplace) over θ with analytic EUBO (peer)",
}
ALGORITHMS = {
    **BASE_ALGORITHMS,
    **{
        f"{alg}@{env}": f"{alg} on {env} (overrides env)"
        for env in DOMAINS
        for alg in BASE_ALGORITHMS
    },
}


@dataclass(frozen=True)
class PreferenceConfig:
    """Settings of the ``preference`` experiment."""

    env: EnvName = "mountain-car"
    """Benchmark domain: mountain-car, acrobot, cartpole, bicycle (chapter-6 variants)."""
    K: int = 0
    """Query trajectory length K; 0 uses the thesis's per domain (10, 10, 20, 300)."""
    n_queries: int = 50
    """Expert queries per run."""
    eval_every: int = 5
    """Queries between two points of the learning curve (the prior is point 0)."""
    sigma_r: float = 1.0
    """σ_r, the expert's response noise (thesis: σ_r² = 1)."""
    prior_mu: float = 0.0
    """Prior mean μ of θ* (thesis: 0)."""
    prior_sigma: float = PRIOR_SIGMA
    """Prior standard deviation σ of θ* (thesis: σ² = 2)."""
    n_candidates: int = 20
    """EBC: candidate queries per selection; pairwise-gp: candidate pairs per EUBO step."""
    qbd_tries: int = 20
    """QBD: start states tried before falling back to the most disagreeing pair."""
    sampler: Literal["nutpie", "nuts", "slice", "smc"] = "nutpie"
    """Sampler of each posterior update: nutpie (the default, NUTS on the compiled bank
    gradient: see docs/decisions.md), or PyMC's nuts, slice or smc."""
    posterior_draws: int = 500
    """Posterior draws per chain per update (SMC: particles per chain)."""
    tune: int = 300
    """Tuning iterations per chain per update (unused by SMC)."""
    chains: int = 2
    """Chains per update (R-hat needs 2)."""
    bank_size: int = 16
    """Bank trajectories per query behind the likelihood's importance-sampling estimate."""
    expert_sims: int = 8
    """Target trajectories the expert averages its dissimilarities over."""
    ebc_posterior: int = 64
    """EBC: posterior draws averaged over."""
    ebc_prior: int = 128
    """EBC: prior draws estimating the ratio of normalising constants (ebc_ratio=prior)."""
    ebc_ratio: Literal["prior", "predictive"] = "predictive"
    """EBC: the ratio of normalising constants P(D)/P(D ∪ d), exactly, as the reciprocal of the
    posterior predictive (the default, ours), or from ebc_prior prior draws (the thesis's, sec.
    6.3.2, whose weights collapse onto one draw within a dozen answers; the thesis figures use
    it; docs/decisions.md)."""
    eval_episodes: int = 10
    """Fresh episodes estimating the MAP policy's expected return at each curve point."""
    horizon: int = 0
    """Evaluation episode cap; 0 uses the domain's (400, 500, 1000, 30000)."""
    baseline_policies: int = 32
    """Prior policies whose mean return is reported as random_policy_return."""

    def validate(self) -> None:
        for name in (
            "n_queries",
            "eval_every",
            "n_candidates",
            "qbd_tries",
            "posterior_draws",
            "tune",
            "chains",
            "bank_size",
            "expert_sims",
            "ebc_posterior",
            "ebc_prior",
            "eval_episodes",
            "baseline_policies",
        ):
            positive_int(name, getattr(self, name))
        for name in ("K", "horizon"):
            check_integer(name, getattr(self, name), 0, ConfigError)
        in_range("sigma_r", self.sigma_r, 1e-6, 1e6)
        in_range("prior_sigma", self.prior_sigma, 1e-6, 1e6)
        in_range("prior_mu", self.prior_mu, -1e6, 1e6)
        if self.eval_every > self.n_queries:
            raise ConfigError(
                f"eval_every must not exceed n_queries ({self.n_queries}), got {self.eval_every}"
            )

    def query_settings(self) -> QuerySettings:
        return QuerySettings(
            sigma_r=self.sigma_r,
            prior_mu=self.prior_mu,
            prior_sigma=self.prior_sigma,
            n_candidates=self.n_candidates,
            qbd_tries=self.qbd_tries,
            ebc_posterior=self.ebc_posterior,
            ebc_prior=self.ebc_prior,
            ebc_ratio=self.ebc_ratio,
            expert_sims=self.expert_sims,
            sampler=SamplerSettings(
                sampler=self.sampler,
                draws=self.posterior_draws,
                tune=self.tune,
                chains=self.chains,
                bank_size=self.bank_size,
            ),
        )


def split_algorithm(algorithm: str, env: str) -> tuple[str, str]:
    """``"ebc@acrobot"`` → (``"ebc"``, ``"acrobot"``); a plain name keeps ``env``."""
    strategy, _, override = algorithm.partition("@")
    return strategy, override or env


@dataclass
class _Tally:
    """A cell's learning curve and per-update timings and diagnostics, as they accumulate."""

    rows: list[tuple[float, float]] = field(default_factory=list)
    select: list[float] = field(default_factory=list)
    update: list[float] = field(default_factory=list)
    r_hat: list[float] = field(default_factory=list)
    ess: list[float] = field(default_factory=list)
    divergences: int = 0

    def add(self, checkpoint: PreferenceCheckpoint) -> None:
        if checkpoint.n_queries > 0:
            self.select.append(checkpoint.select_seconds)
            self.update.append(checkpoint.update_seconds)
        if checkpoint.diagnostics is not None:
            self.r_hat.append(checkpoint.diagnostics.r_hat_max)
            self.ess.append(checkpoint.diagnostics.ess_bulk_min)
            self.divergences += checkpoint.diagnostics.divergences


def run_cell(
    config: PreferenceConfig,
    algorithm: str,
    rng: np.random.Generator,
    progress: bool = False,
    state: CellState | None = None,
) -> CellResult:
    """One run of a query strategy: its learning curve, timings and diagnostics.

    Random, QBD and EBC save their dialogue, curve and randomness into ``state`` at each
    curve point and go on from a save found there, reaching the numbers of an uninterrupted
    cell (an acrobot cell of 100 queries takes hours); ``pairwise-gp`` (a fraction of a
    second per query) runs whole.
    """
    strategy, env = split_algorithm(algorithm, config.env)
    domain = make_domain(env, K=config.K, horizon=config.horizon)
    learn_rng, eval_rng, base_rng = rng.spawn(3)
    settings = config.query_settings()
    tally = _Tally()
    dialogue: PreferenceDialogue | None = None
    if strategy == "pairwise-gp":
        learner = pairwise_gp_learning(domain, settings, config.n_queries, learn_rng, progress)
    else:

        def new_dialogue() -> PreferenceDialogue:
            return PreferenceDialogue(domain, cast(Strategy, strategy), settings, learn_rng)

        def restore(saved: Any) -> tuple[_Tally, PreferenceDialogue]:
            curve = saved["tally"]
            if not isinstance(curve, _Tally) or not curve.rows:
                raise ValueError(f"its curve is {curve!r}, expected a _Tally with points")
            restored = new_dialogue()
            restored.restore(saved["dialogue"])
            eval_rng.bit_generator.state = saved["eval_rng"]
            return curve, restored

        resumed = None if state is None else state.resume(restore, learn_rng, eval_rng)
        tally, dialogue = (_Tally(), new_dialogue()) if resumed is None else resumed
        learner = preference_learning(
            domain,
            cast(Strategy, strategy),
            settings,
            config.n_queries,
            learn_rng,
            progress,
            dialogue=dialogue,
        )
        if resumed is None:  # a restored dialogue's checkpoint is on the curve already
            learner = itertools.chain([dialogue.checkpoint], learner)
    for checkpoint in learner:
        tally.add(checkpoint)
        if checkpoint.n_queries % config.eval_every == 0:
            value = evaluate_policy(domain, checkpoint.theta_map, config.eval_episodes, eval_rng)
            tally.rows.append((float(checkpoint.n_queries), value))
            if state is not None and dialogue is not None:
                state.save(
                    {
                        "dialogue": dialogue.state(),
                        "eval_rng": eval_rng.bit_generator.state,
                        "tally": tally,
                    }
                )
    rows, select, update = tally.rows, tally.select, tally.update
    return CellResult(
        rows=rows,
        metrics={
            "final_value": rows[-1][1],
            "expert_return": target_return(domain, config.eval_episodes, base_rng),
            "random_policy_return": random_policy_return(
                domain, config.baseline_policies, base_rng, config.prior_mu, config.prior_sigma
            ),
            "select_seconds_mean": float(np.mean(select)),
            "update_seconds_mean": float(np.mean(update)),
            "seconds_per_query": float(np.mean(select) + np.mean(update)),
            "r_hat_max": max(tally.r_hat) if tally.r_hat else None,
            "ess_bulk_min": min(tally.ess) if tally.ess else None,
            "divergences": float(tally.divergences),
            "resumes": float(state.resumes if state is not None else 0),
        },
    )


def headline(config: PreferenceConfig, cells: Mapping[str, Sequence[CellResult]]) -> dict[str, Any]:
    """Per env: the expert's and prior policies' returns; per algorithm: final value, the
    seconds per query (selection + update) and the worst R-hat / smallest ESS of any update."""
    envs: dict[str, dict[str, list[float]]] = {}
    out: dict[str, Any] = {}
    for algorithm, results in cells.items():
        _, env = split_algorithm(algorithm, config.env)
        bucket = envs.setdefault(env, {"expert_return": [], "random_policy_return": []})
        for r in results:
            for key in bucket:
                value = r.metrics.get(key)
                if value is not None:
                    bucket[key].append(float(value))

        def mean(key: str, results: Sequence[CellResult] = results) -> float | None:
            vals = [float(v) for r in results if (v := r.metrics.get(key)) is not None]
            return float(np.mean(vals)) if vals else None

        r_hats = [float(v) for r in results if (v := r.metrics.get("r_hat_max")) is not None]
        esses = [float(v) for r in results if (v := r.metrics.get("ess_bulk_min")) is not None]
        out[algorithm] = {
            "env": env,
            "final_value_mean": mean("final_value"),
            "seconds_per_query_mean": mean("seconds_per_query"),
            "select_seconds_mean": mean("select_seconds_mean"),
            "update_seconds_mean": mean("update_seconds_mean"),
            "r_hat_max": max(r_hats) if r_hats else None,
            "ess_bulk_min": min(esses) if esses else None,
        }
    out["expert_return"] = {
        env: float(np.mean(v["expert_return"])) if v["expert_return"] else math.nan
        for env, v in envs.items()
    }
    out["random_policy_return"] = {
        env: float(np.mean(v["random_policy_return"])) if v["random_policy_return"] else math.nan
        for env, v in envs.items()
    }
    return out


EXPERIMENT = Experiment(
    name="preference",
    title="active policy learning from trajectory preference queries (ch. 6)",
    config_cls=PreferenceConfig,
    algorithms=ALGORITHMS,
    run_cell=run_cell,
    x_label="number of expert queries",
    value_label="expected return of the MAP policy",
    value_definition=(
        "mean return of eval_episodes fresh episodes of the true task (evaluation only: the "
        "learner never sees rewards) of the MAP policy after x queries: the posterior draw "
        "of highest energy log P(D|θ)P(θ) for random, qbd and ebc, the compared policy of "
        "highest posterior-mean utility for pairwise-gp; x = 0 is the prior"
    ),
    headline=headline,
    resumable=True,
    added_keys={"ebc_ratio": "prior"},
)

_STRATEGIES = ("random", "qbd", "ebc", "pairwise-gp")
_QUICK = {
    "n_queries": 15,
    "eval_every": 5,
    "eval_episodes": 5,
    "posterior_draws": 80,
    "tune": 80,
    "n_candidates": 10,
    "ebc_posterior": 32,
    "ebc_prior": 64,
}

FIGURES = (
    Figure(
        id="fig6.1",
        title="acrobot K=10, mountain car K=10: MAP return vs queries (Random, QBD, EBC)",
        experiment="preference",
        algorithms=tuple(f"{a}@{env}" for env in ("acrobot", "mountain-car") for a in _STRATEGIES),
        settings={"n_queries": 100, "eval_every": 10, "K": 10, "ebc_ratio": "prior"},
        runs=50,
        quick_settings=_QUICK,
        quick_runs=1,
    ),
    Figure(
        id="fig6.2",
        title="cart-pole K=20, bicycle K=300: MAP return vs queries (Random, QBD, EBC)",
        experiment="preference",
        algorithms=tuple(f"{a}@{env}" for env in ("cartpole", "bicycle") for a in _STRATEGIES),
        settings={"n_queries": 100, "eval_every": 10, "ebc_ratio": "prior"},
        runs=50,
        quick_settings={
            **_QUICK,
            "n_queries": 6,
            "eval_every": 3,
            "bank_size": 8,
            "horizon": 1000,
            "posterior_draws": 60,
            "tune": 60,
        },
        quick_runs=1,
    ),
)

_P1, _P2, _P500 = "fig6.1", "fig6.2", "claim6b-random500"
_PANELS = {"acrobot": _P1, "mountain-car": _P1, "cartpole": _P2, "bicycle": _P2}

#: Runs behind claims that no figure shows (``bayesrl claims`` reads them from results/).
CLAIM_RUNS = (
    Figure(
        id=_P500,
        title="mountain car K=10: 500 Random queries (claim 6b)",
        experiment="preference",
        algorithms=("random@mountain-car",),
        settings={"n_queries": 500, "eval_every": 50, "K": 10, "ebc_ratio": "prior"},
        runs=20,
        quick_settings=_QUICK,
        quick_runs=1,
    ),
)

CLAIMS = (
    Claim(
        id="6a",
        section="sec. 6.4.2",
        thesis="In all domains the learning algorithm successfully learns the target policy. "
        "This is true independent of the query selection procedure used.",
        metric="normalised return of the MAP policy after the last query: 0 = the prior's "
        "random policies, 1 = the expert's target policy",
        predicate="IQM >= 0.8 for random, qbd and ebc on each of the four domains",
        checks=tuple(
            Check(normalised(fig, f"{alg}@{env}"), ">=", 0.8)
            for env, fig in _PANELS.items()
            for alg in ("random", "qbd", "ebc")
        ),
    ),
    Claim(
        id="6b",
        section="sec. 6.4.2",
        thesis="In the Mountain Car domain more than 500 Random queries were needed to match "
        "the performance of 50 EBC queries.",
        metric="mountain car: MAP return after x queries",
        predicate="random after 100 queries (fig. 6.1) and after 500 (its own run) worse than "
        "ebc after 50",
        checks=(
            Check(final(_P1, "random@mountain-car"), "worse", at(_P1, "ebc@mountain-car", 50)),
            Check(final(_P500, "random@mountain-car"), "worse", at(_P1, "ebc@mountain-car", 50)),
        ),
    ),
    Claim(
        id="6c",
        section="sec. 6.4.2",
        thesis="The value of the query selection procedures is particularly high in the "
        "Mountain Car and Cart Pole domains.",
        metric="MAP return after 50 queries",
        predicate="qbd and ebc better than random after 50 queries on mountain car and cart-pole",
        checks=tuple(
            Check(at(fig, f"{alg}@{env}", 50), "better", at(fig, f"random@{env}", 50))
            for env, fig in (("mountain-car", _P1), ("cartpole", _P2))
            for alg in ("qbd", "ebc")
        ),
    ),
    Claim(
        id="6d",
        section="sec. 6.4.2",
        thesis="In Acrobot all of the query selection procedure quickly converge to the target "
        "policy (only 25 queries are needed for Random to identify the target).",
        metric="acrobot: normalised MAP return after 30 queries (the first curve point past 25)",
        predicate="IQM >= 0.9 for random, qbd and ebc",
        checks=tuple(
            Check(normalised(_P1, f"{alg}@acrobot", 30), ">=", 0.9)
            for alg in ("random", "qbd", "ebc")
        ),
    ),
    Claim(
        id="6e",
        section="sec. 6.4.2",
        thesis="Finally, comparing the active learning strategies, we see that EBC has a slight "
        "advantage over QBD in all domains other than Bicycle. [...] The price that EBC pays "
        "for the improved performance is in computation time, as it is about an order of "
        "magnitude slower.",
        metric="final MAP return; seconds per query selection (the posterior update that "
        "follows is the same computation for every strategy)",
        predicate="ebc not below qbd on acrobot, mountain car and cart-pole; ebc's selection "
        "seconds >= 5 × qbd's",
        checks=(
            *(
                Check(final(fig, f"ebc@{env}"), "not below", final(fig, f"qbd@{env}"))
                for env, fig in _PANELS.items()
                if env != "bicycle"
            ),
            *(
                Check(
                    metric(fig, f"ebc@{env}", "select_seconds_mean"),
                    ">=",
                    metric(fig, f"qbd@{env}", "select_seconds_mean"),
                    5.0,
                )
                for env, fig in _PANELS.items()
            ),
        ),
    ),
)

#: Changes of ours past the thesis's method, judged by its claims (``bayesrl claims``).
IMPROVEMENTS = (
    Improvement(
        settings={"ebc_ratio": "predictive"},
        claims=("6a", "6b", "6c", "6e"),
        why="the library's default: EBC's ratio of normalising constants P(D)/P(D ∪ d) is the "
        "reciprocal of the posterior predictive it already estimates, not the thesis's "
        "prior-draw estimate, "
        "whose weights rest on one of 128 draws after a dozen answers (docs/decisions.md); "
        "judged by the claims on EBC, the other strategies' results read from the figure's own",
        affects=tuple(f"ebc@{env}" for env in DOMAINS),
    ),
)
