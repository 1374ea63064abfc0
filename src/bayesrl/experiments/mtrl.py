"""Multi-task RL in the coloured mazes of thesis ch. 3 (figs. 3.4–3.6).

Each run draws a hidden class structure (K classes from the generator's NIW), a sequence of
``train_tasks`` training MDPs and ``test_tasks`` test MDPs (from a class never seen in
training when ``novel_class`` is set: the negative-transfer check). The agent meets the
training tasks in order (alg. 3: ``episodes`` episodes each, then M̂_i joins the estimates
and the hierarchy is refitted), then is evaluated on the test tasks with the hierarchy fixed.

Curves (``curve``):

- ``episodes`` (fig. 3.4): after all training tasks, the total reward of episode x averaged
  over the test tasks;
- ``training-tasks`` (figs. 3.5, 3.6): the total reward of the first episode on the test tasks
  after x training tasks. The uninformed agent does not use training tasks; it is evaluated
  once and its value repeated at every x (the figures' horizontal line).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from tqdm.auto import tqdm

from bayesrl.envs.colored_maze import MTRLTaskDistribution
from bayesrl.errors import ConfigError
from bayesrl.experiments.base import (
    CellResult,
    Experiment,
    Figure,
    headline_entry,
    in_range,
    positive_int,
)
from bayesrl.experiments.claims import (
    Check,
    Claim,
    Improvement,
    NotBelowAtEveryX,
    at,
    cost_at,
    metric,
    per_run,
)
from bayesrl.experiments.store import StoredCell
from bayesrl.inference.mdp_mixture import (
    adjusted_rand_index,
    assignment_probabilities,
    hpd_draw,
)
from bayesrl.policies.mtrl import AgentSettings, MTRLLearner, TaskOutcome, prior_for
from bayesrl.utils import check_integer


@dataclass(frozen=True)
class MTRLConfig:
    """Settings of the ``mtrl`` experiment."""

    domain: int = 1
    """1: fixed goal, tasks differ in colour weights w; 2: the goal cell also varies."""
    size: int = 20
    """Side of the square maze (the thesis: 20 and 30)."""
    n_colors: int = 8
    """Number of colours n; w has 5n entries."""
    n_classes: int = 4
    """True classes K of the hidden task structure."""
    train_tasks: int = 16
    """Training MDPs met in sequence before (or between) the evaluations."""
    test_tasks: int = 50
    """Test MDPs (the thesis: a fixed sample of 50)."""
    k: int = 10
    """Steps acted greedily on one sampled MDP before resampling (alg. 3, line 7)."""
    sigma: float = 0.1
    """Known standard deviation of the reward noise."""
    alpha_prior: str = "1,1"
    """Gamma(shape, rate) prior of the DP concentration alpha, as "shape,rate"."""
    aux_classes: int = 3
    """m, auxiliary classes drawn from G0 for new_class=auxiliary (alg. 5); 0: no new class."""
    new_class: Literal["predictive", "auxiliary"] = "predictive"
    """New-class candidate of a task's class posterior: G0's predictive with weight
    alpha/(N+alpha), or alg. 5's m auxiliary draws from G0 kept for the task."""
    episodes: int = 10
    """Episodes per task (training and, for the episodes curve, test)."""
    max_steps: int = 5000
    """Step cap of one episode."""
    curve: Literal["episodes", "training-tasks"] = "episodes"
    """x axis: test episode (fig. 3.4) or training tasks seen (figs. 3.5, 3.6; first episode)."""
    eval_every: int = 2
    """Training tasks between two evaluations of the training-tasks curve."""
    novel_class: bool = False
    """Test tasks come from a class never used in training (negative-transfer check)."""
    truncation: int = 10
    """Sticks of the truncated Dirichlet process."""
    draws: int = 200
    """Posterior draws per hierarchy refit (pm.sample)."""
    tune: int = 200
    """Tuning steps per hierarchy refit."""
    chains: int = 2
    """Chains per hierarchy refit (run one after the other; 2 or more give an R-hat)."""
    sampler: Literal["marginal", "explicit"] = "marginal"
    """Hierarchy sampler: marginal (NUTS on the summed-out mixture, the default) or explicit
    (Gibbs assignments + NUTS)."""
    class_rule: Literal["sample", "map"] = "sample"
    """Class of each sampled MDP: drawn from its posterior (Thompson sampling), or the
    posterior mode (map: the thesis's rule, sec. 3.5, used by the thesis figures)."""
    class_params: Literal["draw", "predictive", "posterior"] = "posterior"
    """A class of the hierarchy for a new task: the HPD draw's partition with each class's
    mean and variance integrated over every posterior draw (posterior, the default), the
    HPD draw's mean and variance plugged in (draw: the thesis's Ψ̂, used by the thesis
    figures), or the draw's assignments and variances with the class mean integrated out
    (predictive; ``Hierarchy.from_draw``)."""
    measurement_error: bool = False
    """Fit the hierarchy to what each training task measured, with its variance (a
    measurement-error model), instead of the thesis's estimates M̂ taken as exact."""
    tolerance: float = 0.02
    """Relative gap to the least-cost path's expected return that counts as optimal."""

    def validate(self) -> None:
        if self.domain not in (1, 2):
            raise ConfigError(f"domain must be 1 or 2, got {self.domain!r}")
        for name in (
            "size",
            "n_colors",
            "n_classes",
            "test_tasks",
            "k",
            "episodes",
            "max_steps",
            "eval_every",
            "draws",
            "tune",
            "chains",
        ):
            positive_int(name, getattr(self, name))
        if self.size < 4:
            raise ConfigError(f"size must be at least 4, got {self.size!r}")
        check_integer("train_tasks", self.train_tasks, 0, ConfigError)
        check_integer("aux_classes", self.aux_classes, 0, ConfigError)
        check_integer("truncation", self.truncation, 2, ConfigError)
        in_range("sigma", self.sigma, 1e-6, 1e6)
        in_range("tolerance", self.tolerance, 0.0, 1.0)
        self.alpha_gamma()

    def alpha_gamma(self) -> tuple[float, float]:
        """(shape, rate) parsed from ``alpha_prior``."""
        parts = self.alpha_prior.split(",")
        try:
            shape, rate = (float(p) for p in parts)
        except ValueError:
            raise ConfigError(
                f"alpha_prior must be 'shape,rate' with two positive numbers, got "
                f"{self.alpha_prior!r}"
            ) from None
        if not (shape > 0 and rate > 0 and math.isfinite(shape) and math.isfinite(rate)):
            raise ConfigError(
                f"alpha_prior must have a positive shape and rate, got {self.alpha_prior!r}"
            )
        return shape, rate

    def agent_settings(self) -> AgentSettings:
        return AgentSettings(
            k=self.k,
            episodes=self.episodes,
            max_steps=self.max_steps,
            aux_classes=self.aux_classes,
            new_class=self.new_class,
            class_rule=self.class_rule,
        )


ALGORITHMS = {
    "hb-mtrl": "alg. 3: Thompson sampling from the DP mixture over MDP classes (Wilson 2012)",
    "uninformed": "single-task Bayesian RL: the same agent with G0's predictive as prior",
    "pooled": "the naive agent of ch. 3's introduction: all past tasks as one class",
}


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _test_metrics(outcomes: Sequence[TaskOutcome], tolerance: float) -> dict[str, float | None]:
    steps = [o.steps_to_optimal(tolerance) for o in outcomes]
    # A task whose episodes never come within the tolerance counts at all the steps it took:
    # a lower bound on its steps to optimal, so the mean errs against both readings of claim
    # 3a (at most ~100 steps for hb-mtrl, more than 2500 for uninformed) rather than
    # dropping the tasks that did worst.
    censored = [
        float(o.steps.sum() if s is None else s) for o, s in zip(outcomes, steps, strict=True)
    ]
    return {
        "first_episode_return": _mean([float(o.returns[0]) for o in outcomes]),
        "first_episode_steps": _mean([float(o.steps[0]) for o in outcomes]),
        "last_episode_return": _mean([float(o.returns[-1]) for o in outcomes]),
        "optimal_return": _mean([o.optimal for o in outcomes]),
        "steps_to_optimal": _mean(censored),
        "fraction_reaching_optimal": sum(s is not None for s in steps) / len(outcomes),
    }


def run_cell(
    config: MTRLConfig, algorithm: str, rng: np.random.Generator, progress: bool = False
) -> CellResult:
    """One run: a class structure, training and test tasks, the agent's curve and metrics."""
    structure_seed = int(rng.integers(2**31))
    task_rng, agent_rng, eval_rng, summary_rng = rng.spawn(4)
    dist = MTRLTaskDistribution(
        domain=config.domain,  # type: ignore[arg-type]
        size=config.size,
        n_colors=config.n_colors,
        n_classes=config.n_classes + int(config.novel_class),
        sigma=config.sigma,
        seed=structure_seed,
    )
    seen = list(range(config.n_classes))
    train = dist.sample_tasks(config.train_tasks, task_rng, classes=seen)
    test = dist.sample_tasks(
        config.test_tasks, task_rng, classes=[config.n_classes] if config.novel_class else seen
    )
    shape, rate = config.alpha_gamma()
    learner = MTRLLearner(
        agent=algorithm,
        prior=prior_for(dist, shape, rate),
        domain=config.domain,
        settings=config.agent_settings(),
        truncation=config.truncation,
        draws=config.draws,
        tune=config.tune,
        chains=config.chains,
        sampler=config.sampler,
        class_params=config.class_params,
        measurement_error=config.measurement_error,
    )
    rows: list[tuple[float, float]] = []
    bar = tqdm(
        total=config.train_tasks, desc=algorithm, unit="task", leave=False, disable=not progress
    )
    if config.curve == "episodes":
        if algorithm != "uninformed":
            for task in train:
                learner.learn(task, agent_rng)
                bar.update()
        outcomes = learner.evaluate(test, eval_rng)
        returns = np.array([o.returns for o in outcomes])
        rows = [(float(e + 1), float(v)) for e, v in enumerate(returns.mean(axis=0))]
    else:
        grid = set(range(0, config.train_tasks + 1, config.eval_every)) | {config.train_tasks}
        eval_seed = int(eval_rng.integers(2**31))
        outcomes = []
        for i in range(config.train_tasks + 1):
            if i in grid and (algorithm != "uninformed" or not outcomes):
                # Every evaluation replays the same randomness (common random numbers).
                outcomes = learner.evaluate(test, np.random.default_rng(eval_seed), episodes=1)
            if i in grid:
                rows.append((float(i), float(np.mean([o.returns[0] for o in outcomes]))))
            if i < config.train_tasks and algorithm != "uninformed":
                learner.learn(train[i], agent_rng)
                bar.update()
    bar.close()
    metrics: dict[str, float | None] = {
        **_test_metrics(outcomes, config.tolerance),
        "n_classes": float(config.n_classes),
        "classes_in_training": float(len({t.true_class for t in train})),
        "classes_found": None,
        "class_recovery_ari": None,
    }
    found = learner.classes_found(summary_rng)
    metrics["classes_found"] = None if found is None else float(found)
    posteriors: dict[str, Any] = {}
    if learner.idata is not None and algorithm == "hb-mtrl":
        estimates, noise = learner.fit_data()
        probs = assignment_probabilities(learner.idata, estimates, noise)
        truth = [t.true_class for t in train[: len(estimates)]]
        metrics["class_recovery_ari"] = adjusted_rand_index(
            truth, probs[hpd_draw(learner.idata, learner.model)].argmax(-1)
        )
        posteriors["hierarchy"] = learner.idata
    return CellResult(rows=rows, metrics=metrics, posteriors=posteriors)


def headline(config: MTRLConfig, cells: Mapping[str, Sequence[CellResult]]) -> dict[str, Any]:
    """Per algorithm, means over runs: test returns, steps to the least-cost path, classes
    found against ``n_classes`` and against the true classes that occur among the training
    tasks (``classes_in_training``); the curve's first and last points."""
    out: dict[str, Any] = {"n_classes": config.n_classes, "tolerance": config.tolerance}
    for algorithm, results in cells.items():
        out[algorithm] = headline_entry(
            results,
            (
                "first_episode_return",
                "last_episode_return",
                "optimal_return",
                "steps_to_optimal",
                "fraction_reaching_optimal",
                "classes_in_training",
                "classes_found",
                "class_recovery_ari",
            ),
        )
    return out


EXPERIMENT = Experiment(
    name="mtrl",
    title="multi-task RL in coloured mazes: DP mixture over MDP classes (ch. 3)",
    config_cls=MTRLConfig,
    algorithms=ALGORITHMS,
    run_cell=run_cell,
    x_label="test episode (curve=episodes) or training MDPs seen (curve=training-tasks)",
    value_label="total reward per episode on the test MDPs",
    value_definition=(
        "curve=episodes: total (noisy) reward of test episode x, averaged over the test MDPs, "
        "after all training MDPs; curve=training-tasks: total reward of the first episode on "
        "the test MDPs after x training MDPs (uninformed: evaluated once, repeated at each x)"
    ),
    headline=headline,
    added_keys={"class_params": "draw", "measurement_error": False},
)

_QUICK_FIT = {"draws": 150, "tune": 150}

FIGURES = (
    Figure(
        id="fig3.4",
        title="domain 1, 8 colours, 4 classes: average total reward per episode on 50 test MDPs",
        experiment="mtrl",
        algorithms=("hb-mtrl", "uninformed", "pooled"),
        settings={
            "domain": 1,
            "size": 20,
            "n_colors": 8,
            "n_classes": 4,
            "train_tasks": 16,
            "test_tasks": 50,
            "episodes": 10,
            "curve": "episodes",
            "class_rule": "map",
            "class_params": "draw",
        },
        runs=10,
        quick_settings={**_QUICK_FIT, "train_tasks": 8, "test_tasks": 10, "episodes": 5},
        quick_runs=2,
    ),
    Figure(
        id="fig3.5",
        title="domain 2, 20x20: first-episode reward against training MDPs seen",
        experiment="mtrl",
        algorithms=("hb-mtrl", "uninformed", "pooled"),
        settings={
            "domain": 2,
            "size": 20,
            "n_colors": 8,
            "n_classes": 4,
            "train_tasks": 16,
            "test_tasks": 50,
            "episodes": 3,
            "curve": "training-tasks",
            "eval_every": 2,
            "class_rule": "map",
            "class_params": "draw",
        },
        runs=10,
        quick_settings={**_QUICK_FIT, "train_tasks": 8, "test_tasks": 10, "eval_every": 2},
        quick_runs=2,
    ),
    Figure(
        id="fig3.6",
        title="domain 2, 30x30: first-episode reward against training MDPs seen",
        experiment="mtrl",
        algorithms=("hb-mtrl", "uninformed", "pooled"),
        settings={
            "domain": 2,
            "size": 30,
            "n_colors": 8,
            "n_classes": 4,
            "train_tasks": 16,
            "test_tasks": 50,
            "episodes": 3,
            "curve": "training-tasks",
            "eval_every": 2,
            "class_rule": "map",
            "class_params": "draw",
        },
        runs=10,
        quick_settings={**_QUICK_FIT, "train_tasks": 8, "test_tasks": 10, "eval_every": 2},
        quick_runs=2,
    ),
)

_F34, _F35, _F36 = "fig3.4", "fig3.5", "fig3.6"
_HB, _UN = "hb-mtrl", "uninformed"


def _true_classes_found(cell: StoredCell) -> float | None:
    found, truth = cell.metrics.get("classes_found"), cell.metrics.get("classes_in_training")
    return None if found is None or truth is None else float(found == truth)


CLAIMS = (
    Claim(
        id="3a",
        section="sec. 3.6",
        thesis=(
            "After experience in 16 training MDPs the agent finds an optimal least cost "
            "solution in approximately 100 steps [...] In contrast, more than 2500 steps are "
            "required for the uninformed algorithm to reach the same level of performance."
        ),
        metric="steps on a test MDP until the first episode within 2% of the least-cost path",
        predicate="IQM <= 200 steps for hb-mtrl; >= 2500 for uninformed",
        checks=(
            Check(metric(_F34, _HB, "steps_to_optimal", "steps to optimal"), "<=", 200.0),
            Check(metric(_F34, _UN, "steps_to_optimal", "steps to optimal"), ">=", 2500.0),
        ),
    ),
    Claim(
        id="3b",
        section="sec. 3.6",
        thesis=(
            "The curves also indicate that the algorithm avoids negative transfer. Exploring "
            "according to the estimated posterior leads to consistently improved performance."
        ),
        metric="total reward per test episode (fig. 3.4's curves)",
        # Not "its final value better": in domain 1 both agents reach the least-cost path
        # within the figure's episodes ("convergence to the optimal policy occurs early",
        # sec. 3.6), so the final values tie whatever the transfer; the improvement the
        # sentence reports is before convergence, and largest in the first episode.
        predicate="hb-mtrl not below uninformed at any episode; better in the first episode",
        checks=(
            NotBelowAtEveryX(_F34, _HB, _UN),
            Check(at(_F34, _HB, 1), "better", at(_F34, _UN, 1)),
        ),
    ),
    Claim(
        id="3c",
        section="sec. 3.6",
        thesis="We also observed that the inference procedure finds the true number of "
        "underlying classes.",
        metric="per run, 1 if the posterior mode of occupied classes equals the true classes "
        "among the training tasks",
        predicate="IQM over runs >= 0.8",
        checks=(
            Check(per_run(_F34, _HB, "true class count found", _true_classes_found), ">=", 0.8),
        ),
    ),
    Claim(
        id="3d",
        section="sec. 3.6",
        thesis="The observed improvement in average total reward during the first episode is "
        "dramatic. The cost of exploration is reduced by almost a full magnitude after ten tasks.",
        metric="cost (minus the total reward) of the first test episode after 10 training MDPs, "
        "domain 2, 20x20",
        predicate="hb-mtrl's cost <= uninformed's / 8",
        checks=(Check(cost_at(_F35, _HB, 10), "<=", cost_at(_F35, _UN, 10), 1 / 8),),
    ),
    Claim(
        id="3e",
        section="sec. 3.6",
        thesis="This intelligent search process is much more efficient than the nearly "
        "exhaustive search performed by the uninformed agent. This is particularly true in "
        "larger maps (Figure 3.6).",
        metric="first-episode cost after 10 training MDPs, domain 2, 30x30",
        predicate="hb-mtrl's cost <= uninformed's / 8 at 30x30",
        checks=(Check(cost_at(_F36, _HB, 10), "<=", cost_at(_F36, _UN, 10), 1 / 8),),
    ),
    Claim(
        id="3f",
        section="sec. 3.6",
        thesis="The algorithm is also observed to avoid any significant level of negative "
        "transfer. The ability to propose new classes prevents the past task experience from "
        "overwhelming the information in the current observation set.",
        metric="first-episode total reward against training MDPs seen (figs. 3.5, 3.6)",
        predicate="hb-mtrl not below uninformed at any x, 20x20 and 30x30",
        checks=(NotBelowAtEveryX(_F35, _HB, _UN), NotBelowAtEveryX(_F36, _HB, _UN)),
    ),
)

#: Changes of ours past the thesis's method, judged by its claims (``bayesrl claims``).
IMPROVEMENTS = (
    Improvement(
        settings={"class_params": "posterior"},
        claims=("3d", "3e", "3f"),
        why="the library's default: a new task's class is the HPD draw's partition with each "
        "class's mean and variance integrated over every posterior draw, not the HPD draw's "
        "values plugged in (the thesis's Ψ̂, whose variances fitted to 2-3 tasks are too "
        "narrow; docs/decisions.md)",
    ),
)
