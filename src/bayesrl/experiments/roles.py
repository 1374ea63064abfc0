"""Role discovery and transfer in tactical battles (thesis ch. 4, figs. 4.5–4.8).

A run plays one target map (``map``) with one algorithm:

- ``bps``: Bayesian Policy Search with the role DP prior (alg. 6–7). With ``prior`` set it
  first learns roles on a source map, from ``expert_episodes`` expert battles
  (``expert:M``) or from ``prior_episodes`` battles of its own BPS (``bps:M``), and carries
  them to the target map (sec. 4.4). With ``prior=none`` and ``expert_episodes`` > 0 it first
  learns from that many expert battles of the target map itself (``episodes=0`` is learning
  from the expert alone).
- ``bps-fresh``: the same algorithm never given a prior (fig. 4.8's "BPS" next to
  "BPS: BPS Map 1").
- ``bps-independent``, ``bps-single``: BPS with every unit its own role, or one role for all
  (they cannot use transferred roles; with ``prior=none`` they see the same expert battles).
- ``olpomdp``: independent log-linear policies per unit by OLPOMDP (Baxter et al. 2001).
- ``random``: θ = 0, uniform over valid actions; ``expert``: the hand-set expert of the map
  (reference lines, evaluated once and repeated at each x).

x = battles of experience on the target map; value = the mean total reward of the selected
policy over ``eval_episodes`` fresh battles. Per run, ``win_rate`` is the fraction of
``final_eval_episodes`` fresh battles the final policy wins, ``roles`` the partition of
the units it plays, and (BPS cells) ``importance_*`` (``source_importance_*`` for the
source map) the weights behind the last selected policy's Û: ESS, Pareto k̂, the share of
the largest term and its battle's shifted return against the best stored one
(:class:`~bayesrl.inference.role_prior.ImportanceDiagnostics`).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import arviz as az
import numpy as np
from tqdm.auto import tqdm

from bayesrl.envs.battle import (
    MAPS,
    N_ACTION_FEATURES,
    BattleCore,
    evaluate,
    expert_theta,
    play,
)
from bayesrl.errors import ConfigError
from bayesrl.experiments.base import (
    CellResult,
    CellState,
    Experiment,
    Figure,
    headline_entry,
    idata_from_payload,
    idata_payload,
    positive_int,
)
from bayesrl.experiments.claims import Check, Claim, final, metric, per_run
from bayesrl.experiments.store import StoredCell
from bayesrl.inference.role_prior import partition_mode
from bayesrl.models.role_prior import Structure, TransferredRoles
from bayesrl.policies.baselines.olpomdp import OLPOMDPSettings, team_olpomdp_episode
from bayesrl.policies.bps import (
    ESTIMATORS,
    BayesianPolicySearch,
    BPSIteration,
    BPSSettings,
    transferred_roles,
    unit_names,
)
from bayesrl.utils import FloatArray, IntArray, check_integer


@dataclass(frozen=True)
class RolesConfig:
    """Settings of the ``roles`` experiment."""

    map: int = 4
    """Target map (1–5, thesis Table 4.1)."""
    prior: str = "none"
    """Roles carried to the target map by bps: none, expert:M (learnt from expert battles on
    map M) or bps:M (learnt by BPS on map M)."""
    expert_episodes: int = 40
    """Expert battles: on the source map for prior=expert:M; on the target map (learning
    from the expert before RL) for prior=none; unused for prior=bps:M."""
    prior_episodes: int = 200
    """Battles of BPS on the source map for prior=bps:M."""
    episodes: int = 200
    """Battles of experience on the target map (x axis)."""
    episodes_per_iteration: int = 10
    """n, battles acted with each selected policy before the next inference (alg. 6)."""
    mcmc_draws: int = 100
    """T, draws of q per iteration from which the policy is selected (eq. 4.11)."""
    tune: int = 100
    """Tuning steps before the draws."""
    max_treedepth: int = 4
    """NUTS tree-depth cap (2^depth − 1 leapfrog steps per draw at most)."""
    max_roles: int = 0
    """Role slots of the target map (the DP truncation); 0: one per unit."""
    sigma: float = 3.0
    """Standard deviation of G0 = N(0, σ²I) over role parameters."""
    alpha: float = 1.0
    """DP concentration α (eq. 4.7)."""
    frozen_roles: bool = True
    """Transferred role parameters stay fixed (sec. 4.4: "we fix the set of previously
    identified roles"); false samples them too, with prior N(θ_source, σ²I)."""
    estimator: str = "ordinary"
    """Importance-sampling estimate of Û: ordinary, weighted (Shelton 2001) or auto; see
    :attr:`bayesrl.policies.bps.BPSSettings.estimator` for which learns from what."""
    eval_episodes: int = 20
    """Fresh battles scoring the selected policy at each point of the curve."""
    final_eval_episodes: int = 100
    """Fresh battles giving each run's final win rate."""
    olpomdp_step_size: float = 0.01
    """OLPOMDP's step size α."""
    olpomdp_trace_decay: float = 0.9
    """OLPOMDP's eligibility-trace decay β."""

    def validate(self) -> None:
        if self.map not in MAPS:
            raise ConfigError(f"map must be one of {sorted(MAPS)}, got {self.map!r}")
        self.source()
        check_integer("expert_episodes", self.expert_episodes, 0, ConfigError)
        check_integer("episodes", self.episodes, 0, ConfigError)
        for name in (
            "episodes_per_iteration",
            "mcmc_draws",
            "max_treedepth",
            "eval_episodes",
            "final_eval_episodes",
            "prior_episodes",
        ):
            positive_int(name, getattr(self, name))
        check_integer("tune", self.tune, 0, ConfigError)
        check_integer("max_roles", self.max_roles, 0, ConfigError)
        if self.estimator not in ESTIMATORS:
            raise ConfigError(
                f"estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}"
            )
        for name in ("sigma", "alpha", "olpomdp_step_size"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number, got {value!r}")
        if not 0 <= self.olpomdp_trace_decay < 1:
            raise ConfigError(
                f"olpomdp_trace_decay must lie in [0, 1), got {self.olpomdp_trace_decay!r}"
            )
        if self.prior.startswith("expert:") and self.expert_episodes == 0:
            raise ConfigError("prior=expert:M needs expert_episodes > 0")
        if self.prior == "none" and self.expert_episodes == 0 and self.episodes == 0:
            raise ConfigError("nothing to learn from: expert_episodes=0 and episodes=0")

    def source(self) -> tuple[str, int] | None:
        """``(kind, map)`` of the prior, or None."""
        if self.prior == "none":
            return None
        kind, _, number = self.prior.partition(":")
        if kind not in ("expert", "bps") or not number.isdigit() or int(number) not in MAPS:
            raise ConfigError(
                f"prior={self.prior!r} is not understood; expected none, expert:M or bps:M "
                f"with M in {sorted(MAPS)}"
            )
        return kind, int(number)

    def bps_settings(self, structure: Structure = "dp") -> BPSSettings:
        return BPSSettings(
            structure=structure,
            episodes_per_iteration=self.episodes_per_iteration,
            draws=self.mcmc_draws,
            tune=self.tune,
            max_treedepth=self.max_treedepth,
            max_roles=self.max_roles or None,
            sigma=self.sigma,
            alpha=self.alpha,
            estimator=self.estimator,  # type: ignore[arg-type]
            eval_episodes=self.eval_episodes,
        )


ALGORITHMS = {
    "bps": "BPS with the role DP prior, roles transferred per `prior` (Wilson 2012, ch. 4)",
    "bps-fresh": "BPS with the role DP prior, never given a prior (fig. 4.8's BPS)",
    "bps-independent": "BPS, every unit its own role (thesis baseline)",
    "bps-single": "BPS, one role for all units (thesis baseline)",
    "olpomdp": "independent log-linear policies by OLPOMDP (Baxter et al. 2001)",
    "random": "theta = 0: uniform over valid actions (reference line)",
    "expert": "the map's hand-set expert policy (reference line)",
}

STRUCTURES: dict[str, Structure] = {
    "bps": "dp",
    "bps-fresh": "dp",
    "bps-independent": "independent",
    "bps-single": "single",
}


def describe_roles(core: BattleCore, assignment: Sequence[int] | IntArray) -> str:
    """A partition as text: ``archer0 archer1 | ballista5``, roles by first unit."""
    names = unit_names(core)
    groups: dict[int, list[str]] = {}
    for u, c in enumerate(assignment):
        groups.setdefault(int(c), []).append(names[u])
    return " | ".join(" ".join(g) for g in groups.values())


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(2**31))


def _iteration_payload(iteration: BPSIteration) -> dict[str, Any]:
    """A :class:`BPSIteration` for a :class:`~bayesrl.experiments.base.CellState` save."""
    idata = None if iteration.idata is None else idata_payload(iteration.idata)
    return {"iteration": dataclasses.replace(iteration, idata=None), "idata": idata}


def _iteration_from(payload: Mapping[str, Any] | None) -> BPSIteration | None:
    if payload is None:
        return None
    iteration = payload["iteration"]
    if not isinstance(iteration, BPSIteration):
        raise ValueError(f"expected a saved BPSIteration, got {type(iteration).__name__}")
    idata = None if payload["idata"] is None else idata_from_payload(payload["idata"])
    return dataclasses.replace(iteration, idata=idata)


@dataclass
class _Phase:
    """Where a BPS cell is: the search of its current phase (``"source"``: BPS on the
    source map of ``prior=bps:M``; ``"target"``: the target map), the battles it runs to,
    the curve so far (target phase), its latest inference, and what the source phase left:
    metrics, posteriors and the transferred roles."""

    name: str
    search: BayesianPolicySearch
    total: int
    last: BPSIteration | None = None
    rows: list[tuple[float, float]] = field(default_factory=list)
    expert_seen: int = 0
    metrics: dict[str, Any] = field(default_factory=dict)
    posteriors: dict[str, az.InferenceData] = field(default_factory=dict)
    transferred: TransferredRoles | None = None

    def save(self, state: CellState | None, rng: np.random.Generator) -> None:
        """Save everything the cell needs to go on from here, the cell's generator too."""
        if state is None:
            return
        state.save(
            {
                "phase": self.name,
                "rng": rng.bit_generator.state,
                "search": self.search.state(),
                "total": self.total,
                "last": None if self.last is None else _iteration_payload(self.last),
                "rows": list(self.rows),
                "expert_seen": self.expert_seen,
                "metrics": dict(self.metrics),
                "posteriors": {k: idata_payload(v) for k, v in self.posteriors.items()},
                "transferred": self.transferred,
            }
        )

    def advance(self, progress: bool, state: CellState | None, rng: np.random.Generator) -> None:
        """Algorithm 6 until ``total`` battles are stored, saving after every inference."""

        def done(iteration: BPSIteration) -> None:
            self.last = iteration
            if self.name == "target":
                self.rows.append(_row(iteration, self.expert_seen))
            self.save(state, rng)

        self.search.search_until(self.total, progress, done)


def _row(iteration: BPSIteration, expert_seen: int) -> tuple[float, float]:
    return (float(iteration.episodes - expert_seen), iteration.evaluation.mean_return)


def _restore_phase(
    config: RolesConfig, algorithm: str, saved: Mapping[str, Any], rng: np.random.Generator
) -> _Phase:
    """The :class:`_Phase` of a cell's save (raises if the save is not one of this cell)."""
    name = saved["phase"]
    transferred = saved["transferred"]
    if name == "source":
        source = config.source()
        if algorithm != "bps" or source is None or source[0] != "bps":
            raise ValueError(f"a source-phase save, but {algorithm} has no BPS source phase")
        core, settings = BattleCore(source[1]), config.bps_settings()
    elif name == "target":
        core, settings = BattleCore(config.map), config.bps_settings(STRUCTURES[algorithm])
    else:
        raise ValueError(f"phase {name!r}, expected source or target")
    if transferred is not None and not isinstance(transferred, TransferredRoles):
        raise ValueError(f"transferred roles of type {type(transferred).__name__}")
    search = BayesianPolicySearch(core, settings, transferred if name == "target" else None)
    search.restore(saved["search"])
    rng.bit_generator.state = saved["rng"]
    return _Phase(
        name,
        search,
        int(saved["total"]),
        _iteration_from(saved["last"]),
        [(float(x), float(v)) for x, v in saved["rows"]],
        int(saved["expert_seen"]),
        dict(saved["metrics"]),
        {k: idata_from_payload(v) for k, v in saved["posteriors"].items()},
        transferred,
    )


def _learn_source(
    config: RolesConfig,
    kind: str,
    source_map: int,
    rng: np.random.Generator,
    progress: bool,
    state: CellState | None,
    resumed: _Phase | None,
) -> tuple[BayesianPolicySearch, BPSIteration]:
    """Roles on the source map: from expert battles, or from BPS's own battles (saved after
    every inference, and gone on from ``resumed``, a source-phase save)."""
    if resumed is not None:
        phase = resumed
    else:
        core = BattleCore(source_map)
        search = BayesianPolicySearch(core, config.bps_settings(), seed=_seed(rng))
        if kind == "expert":
            theta = expert_theta(core)
            search.observe(play(core, theta, config.expert_episodes, rng), theta)
            return search, search.infer()
        search.evaluate()  # the score of BPS's starting policy: drawn, as it always was
        phase = _Phase("source", search, config.prior_episodes)
    phase.advance(progress, state, rng)
    assert phase.last is not None  # prior_episodes >= 1: at least one inference
    return phase.search, phase.last


def _bps_cell(
    config: RolesConfig,
    algorithm: str,
    rng: np.random.Generator,
    progress: bool,
    state: CellState | None = None,
) -> CellResult:
    """One BPS run (bps, bps-fresh, bps-independent, bps-single) on the target map.

    It saves its progress into ``state`` after every inference (and after the source
    phase) and goes on from a save found there, to the numbers of an uninterrupted cell:
    the stored battles, the policy, the curve, the latest posterior and every generator are
    in the save (a fig4.7 cell at the thesis's budget takes about an hour).
    """
    core = BattleCore(config.map)
    resumed = (
        None
        if state is None
        else state.resume(lambda saved: _restore_phase(config, algorithm, saved, rng), rng)
    )
    if resumed is not None and resumed.name == "target":
        phase = resumed
    else:
        phase = _target_phase(config, algorithm, core, rng, progress, state, resumed)
        phase.save(state, rng)
    phase.advance(progress, state, rng)
    search, metrics, posteriors = phase.search, phase.metrics, phase.posteriors
    final = search.evaluate(config.final_eval_episodes)
    metrics.update(win_rate=final.win_rate, final_return=final.mean_return)
    metrics["roles"] = describe_roles(core, search.policy.assignment)
    metrics["n_roles"] = float(len(set(search.policy.assignment.tolist())))
    metrics["resumes"] = float(state.resumes if state is not None else 0)
    last = phase.last
    if last is not None and last.importance is not None:
        metrics.update(last.importance.as_metrics("importance_"))
    if last is not None and last.estimator is not None:
        metrics["estimator"] = last.estimator
    if last is not None and last.idata is not None:
        posteriors["final"] = last.idata
        if STRUCTURES[algorithm] == "dp":
            mode, frequency = partition_mode(last.idata)
            metrics["partition_mode"] = describe_roles(core, mode)
            metrics["partition_mode_frequency"] = frequency
    return CellResult(rows=phase.rows, metrics=metrics, posteriors=posteriors)


def _target_phase(
    config: RolesConfig,
    algorithm: str,
    core: BattleCore,
    rng: np.random.Generator,
    progress: bool,
    state: CellState | None,
    resumed: _Phase | None,
) -> _Phase:
    """The source phase (if any), then the target map's search up to its first curve
    point: the starting policy's score, or the policy learnt from the target's expert."""
    posteriors: dict[str, az.InferenceData] = {}
    metrics: dict[str, Any] = {}
    transferred = None
    source = config.source() if algorithm == "bps" else None
    if source is not None:
        kind, source_map = source
        source_search, source_iteration = _learn_source(
            config, kind, source_map, rng, progress, state, resumed
        )
        transferred = transferred_roles(
            source_iteration.policy, source_search.unit_features, config.frozen_roles
        )
        if source_iteration.idata is not None:
            posteriors["source"] = source_iteration.idata
        metrics["source_win_rate"] = source_iteration.evaluation.win_rate
        metrics["source_roles"] = describe_roles(
            source_search.core, source_iteration.policy.assignment
        )
        if source_iteration.importance is not None:
            metrics.update(source_iteration.importance.as_metrics("source_importance_"))
        if source_iteration.estimator is not None:
            metrics["source_estimator"] = source_iteration.estimator
    search = BayesianPolicySearch(
        core, config.bps_settings(STRUCTURES[algorithm]), transferred, seed=_seed(rng)
    )
    expert_seen, last = 0, None
    if config.prior == "none" and config.expert_episodes > 0:
        metrics["win_rate_before"] = search.evaluate(config.final_eval_episodes).win_rate
        theta = expert_theta(core)
        search.observe(play(core, theta, config.expert_episodes, rng), theta)
        expert_seen = config.expert_episodes
        first = last = search.infer()
        if config.episodes:
            search.evaluate()  # the start score of the search that follows, as ever drawn
    else:
        first = BPSIteration(search.experience.n_episodes, search.policy, search.evaluate())
    return _Phase(
        "target",
        search,
        search.experience.n_episodes + config.episodes,
        last,
        [_row(first, expert_seen)],
        expert_seen,
        metrics,
        posteriors,
        transferred,
    )


def _olpomdp_cell(config: RolesConfig, rng: np.random.Generator, progress: bool) -> CellResult:
    core = BattleCore(config.map)
    settings = OLPOMDPSettings(config.olpomdp_step_size, config.olpomdp_trace_decay)
    theta: FloatArray = np.zeros((core.n_friendly, N_ACTION_FEATURES))

    def score(n: int) -> tuple[float, float]:
        outcome = evaluate(core, theta, n, rng)
        return float(outcome.returns.mean()), float(outcome.won.mean())

    rows = [(0.0, score(config.eval_episodes)[0])]
    for episode in tqdm(range(1, config.episodes + 1), disable=not progress, desc="OLPOMDP"):
        theta = team_olpomdp_episode(core, theta, settings, rng).theta
        if episode % config.episodes_per_iteration == 0 or episode == config.episodes:
            rows.append((float(episode), score(config.eval_episodes)[0]))
    final_return, win_rate = score(config.final_eval_episodes)
    return CellResult(rows, {"win_rate": win_rate, "final_return": final_return})


def _reference_cell(config: RolesConfig, algorithm: str, rng: np.random.Generator) -> CellResult:
    core = BattleCore(config.map)
    if algorithm == "expert":
        theta = expert_theta(core)
    else:
        theta = np.zeros((core.n_friendly, N_ACTION_FEATURES))
    outcome = evaluate(core, theta, config.final_eval_episodes, rng)
    value = float(outcome.returns.mean())
    n = config.episodes_per_iteration
    xs = [0, *range(n, config.episodes, n), config.episodes] if config.episodes else [0]
    rows = [(float(x), value) for x in dict.fromkeys(xs)]
    return CellResult(rows, {"win_rate": float(outcome.won.mean()), "final_return": value})


def run_cell(
    config: RolesConfig,
    algorithm: str,
    rng: np.random.Generator,
    progress: bool = False,
    state: CellState | None = None,
) -> CellResult:
    """One run of ``algorithm`` on the target map: its curve, win rate and roles.

    BPS cells save their progress into ``state`` after every inference and go on from a
    save found there (:func:`_bps_cell`); olpomdp and the reference lines run whole."""
    if algorithm in STRUCTURES:
        return _bps_cell(config, algorithm, rng, progress, state)
    if algorithm == "olpomdp":
        return _olpomdp_cell(config, rng, progress)
    return _reference_cell(config, algorithm, rng)


def headline(config: RolesConfig, cells: Mapping[str, Sequence[CellResult]]) -> dict[str, Any]:
    """Per algorithm: mean win rate and final return over runs, the curve's first and last
    means, and the most frequent role partition of the final policies."""
    out: dict[str, Any] = {"map": config.map, "prior": config.prior}
    for algorithm, results in cells.items():
        entry = headline_entry(
            results, ("win_rate", "final_return", "win_rate_before", "source_win_rate", "n_roles")
        )
        roles = Counter(str(r.metrics["roles"]) for r in results if "roles" in r.metrics)
        if roles:
            entry["roles"], count = roles.most_common(1)[0]
            entry["roles_runs"] = count
        out[algorithm] = entry
    return out


EXPERIMENT = Experiment(
    name="roles",
    title="tactical battles: BPS with a DP prior over multi-agent roles, transfer (ch. 4)",
    config_cls=RolesConfig,
    algorithms=ALGORITHMS,
    run_cell=run_cell,
    resumable=True,
    x_label="battles of experience on the target map",
    value_label="average total reward per battle of the selected policy",
    value_definition=(
        "mean total reward of the policy selected after x battles of experience on the target "
        "map, over eval_episodes fresh battles (random and expert: evaluated once, repeated)"
    ),
    headline=headline,
)

_BASELINES = ("bps-independent", "bps-single", "olpomdp")
_QUICK = {
    "episodes": 40,
    "episodes_per_iteration": 20,
    "mcmc_draws": 40,
    "tune": 40,
    "max_treedepth": 3,
    "eval_episodes": 10,
    "final_eval_episodes": 40,
    "prior_episodes": 40,
}

FIGURES = (
    Figure(
        id="fig4.5",
        title="map 4: RL after learning roles from expert play on map 1",
        experiment="roles",
        algorithms=("bps", *_BASELINES),
        settings={"map": 4, "prior": "expert:1", "expert_episodes": 40, "episodes": 200},
        runs=20,
        quick_settings=_QUICK,
        quick_runs=1,
    ),
    Figure(
        id="fig4.6",
        title="map 5: RL after learning roles from expert play on map 2",
        experiment="roles",
        algorithms=("bps", *_BASELINES),
        settings={"map": 5, "prior": "expert:2", "expert_episodes": 40, "episodes": 200},
        runs=20,
        quick_settings=_QUICK,
        quick_runs=1,
    ),
    Figure(
        id="fig4.7",
        title="map 4: learning roles by RL, no transfer",
        experiment="roles",
        algorithms=("bps", *_BASELINES),
        settings={"map": 4, "prior": "none", "expert_episodes": 0, "episodes": 400},
        runs=20,
        quick_settings=_QUICK,
        quick_runs=1,
    ),
    Figure(
        id="fig4.8",
        title="map 5: learning roles by RL, and BPS with the roles BPS learnt on map 1 "
        "(fig. 4.8's map-4 panel is fig4.7)",
        experiment="roles",
        algorithms=("bps", "bps-fresh", *_BASELINES, "random"),
        settings={
            "map": 5,
            "prior": "bps:1",
            "prior_episodes": 200,
            "expert_episodes": 0,
            "episodes": 400,
        },
        runs=20,
        quick_settings=_QUICK,
        quick_runs=1,
    ),
)


def _roles_of(cell: StoredCell) -> list[set[str]]:
    """The final policy's partition, from its ``roles`` text (``a0 a1 | b5``)."""
    text = cell.metrics.get("roles")
    if not isinstance(text, str):
        return []
    return [set(group.split()) for group in text.split("|")]


def _two_roles_archers_and_ballista(cell: StoredCell) -> float | None:
    roles = _roles_of(cell)
    if not roles:
        return None
    expected = [
        {u for r in roles for u in r if u.startswith("archer")},
        {u for r in roles for u in r if u.startswith("ballista")},
    ]
    return float(sorted(map(sorted, roles)) == sorted(map(sorted, expected)))


def _knight_alone(cell: StoredCell) -> float | None:
    roles = _roles_of(cell)
    knights = [r for r in roles if any(u.startswith("knight") for u in r)]
    if not knights:
        return None
    return float(all(all(u.startswith("knight") for u in r) for r in knights))


#: Runs behind claims that no figure shows: BPS learning from 40 expert battles alone.
CLAIM_RUNS = tuple(
    Figure(
        id=f"claim4a-map{m}",
        title=f"map {m}: BPS learning from 40 expert battles (claims 4a, 4b)",
        experiment="roles",
        algorithms=("bps", "bps-independent", "bps-single"),
        settings={"map": m, "prior": "none", "expert_episodes": 40, "episodes": 0},
        runs=10,
        quick_settings=_QUICK,
        quick_runs=1,
    )
    for m in (1, 2, 3)
)

_B = "bps"

CLAIMS = (
    Claim(
        id="4a",
        section="sec. 4.5",
        thesis="In each case, the algorithm is provided with 40 episodes of observed "
        "performance of high-quality (expertly coded) policies [...] In all three cases the "
        "agents win 100 percent of games after learning (prior to learning no games are won).",
        metric="fraction of final_eval_episodes battles won before and after learning from "
        "40 expert battles, maps 1, 2, 3",
        predicate="IQM win rate >= 0.95 after, <= 0.05 before, on each map",
        checks=tuple(
            check
            for m in (1, 2, 3)
            for check in (
                Check(metric(f"claim4a-map{m}", _B, "win_rate", "win rate"), ">=", 0.95),
                Check(
                    metric(f"claim4a-map{m}", _B, "win_rate_before", "win rate before"),
                    "<=",
                    0.05,
                ),
            )
        ),
    ),
    Claim(
        id="4b",
        section="sec. 4.5",
        thesis="Two roles are found for the first map, which correspond to archers defending "
        "the ballista and the ballista attacking the enemy base. The algorithm discovers that "
        "the knight deserves its own role in map 2.",
        metric="per run, 1 if the final policy's partition is as the thesis says",
        predicate="IQM >= 0.8: archers | ballista on map 1; the knight alone on map 2",
        checks=(
            Check(
                per_run("claim4a-map1", _B, "archers | ballista", _two_roles_archers_and_ballista),
                ">=",
                0.8,
            ),
            Check(per_run("claim4a-map2", _B, "knight alone", _knight_alone), ">=", 0.8),
        ),
    ),
    Claim(
        id="4c",
        section="sec. 4.5",
        thesis="The curve (BPS:Expert Map 1) illustrates the advantages of transfer using the "
        "prior distribution learned from expert samples on Map 1. [...] We see similar results "
        "for the more complex Map 5 [...] Our learning algorithm, with the improved prior "
        "distribution, substantially outperforms the baselines.",
        metric="average total reward per battle of the final policy, maps 4 and 5",
        predicate="bps better than bps-independent, bps-single and olpomdp on both maps",
        checks=tuple(
            Check(final(fig, _B), "better", final(fig, other))
            for fig in ("fig4.5", "fig4.6")
            for other in _BASELINES
        ),
    ),
    Claim(
        id="4d",
        section="sec. 4.5",
        thesis="Given the less informed prior many more episodes are required before an "
        "optimal policy is found. However, the algorithm does eventually learning a winning "
        "policy. This is a substantial benefit over the baseline algorithms which do not win "
        "games when provided with the same amount of experience.",
        metric="map 4 without transfer: win rate of the final policy",
        predicate="bps's IQM win rate >= 0.8; each baseline's <= 0.1",
        checks=(
            Check(metric("fig4.7", _B, "win_rate", "win rate"), ">=", 0.8),
            *(
                Check(metric("fig4.7", other, "win_rate", "win rate"), "<=", 0.1)
                for other in _BASELINES
            ),
        ),
    ),
    Claim(
        id="4e",
        section="sec. 4.5",
        thesis="As shown in Figure 4.8(c) BPS without transfer performs no better than the "
        "baselines on this problem. [...] BPS:BPS Map 1; the prior learned in the simpler "
        "problem make the harder problem tractable.",
        metric="map 5: average total reward per battle of the final policy",
        predicate="bps (roles from BPS on map 1) better than bps-fresh and every baseline; "
        "bps-fresh not better than bps-independent",
        checks=(
            Check(final("fig4.8", _B), "better", final("fig4.8", "bps-fresh")),
            *(Check(final("fig4.8", _B), "better", final("fig4.8", o)) for o in _BASELINES),
            Check(final("fig4.8", "bps-independent"), "not below", final("fig4.8", "bps-fresh")),
        ),
    ),
)
