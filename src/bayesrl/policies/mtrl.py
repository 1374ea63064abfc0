"""The hierarchical Bayesian MTRL agent of thesis ch. 3 (alg. 3) and its baselines.

Algorithm 3, top to bottom:

1. Ψ̂ is fixed for the task (:class:`~bayesrl.inference.mdp_mixture.Hierarchy`).
2. Until the task's episodes are spent: sample an MDP from Pr(M | O_i, Ψ̂) — a class from the
   exact class posterior, then w from that class's conjugate posterior and (domain 2) a goal
   cell from its goal posterior (:class:`~bayesrl.inference.task_posterior.TaskPosterior`);
   solve it (:func:`plan`); act greedily for k steps; add the k observations.
3. At the end of the task, M̂_i (w's posterior mean given the task's own observations under
   G0's predictive, and the goal cell found) joins the estimates and the hierarchy is refitted
   (:class:`MTRLLearner`).

Baselines (:data:`AGENTS`): ``hb-mtrl`` (the DP mixture refitted with ``pm.sample``),
``uninformed`` (G0's predictive only: single-task Bayesian RL) and ``pooled`` (every past task
in one class: the naive agent of the chapter's introduction).

Planning. Sampled MDPs have deterministic transitions, a known goal and costs −w·q(s′); the
least-cost path is then a shortest-path problem, solved exactly by Dijkstra's algorithm
(``scipy.sparse.csgraph``) from the goal on the reversed transition graph. Costs of a sampled
w can be negative (a "reward" cell), which makes the undiscounted episodic problem unbounded;
the planner floors every cost at ``min_cost`` (our convention). :func:`value_iteration` is the
same Bellman backup, vectorised over the ``n_states x 4`` table, kept as the reference the
shortest path is tested against and for discounted planning; it needs many sweeps where
Dijkstra needs one pass (docs/decisions.md; ``benchmarks/bench_mtrl.py`` times both).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import arviz as az
import numpy as np

from bayesrl.envs.colored_maze import (
    MazeTask,
    MTRLTaskDistribution,
    TabularMaze,
    optimal_return,
    reverse_graph,
    shortest_path_values,
)
from bayesrl.inference.mdp_mixture import (
    ClassParams,
    Hierarchy,
    MixtureFitter,
    NewClass,
    assignment_probabilities,
    hpd_draw,
    occupied_classes,
    posterior_mode,
)
from bayesrl.inference.task_posterior import TaskPosterior
from bayesrl.models.mdp_mixture import Assignments, ClassPrior
from bayesrl.utils import FloatArray, IntArray, check_integer, check_positive_int

AgentName = Literal["hb-mtrl", "uninformed", "pooled"]
AGENTS: tuple[str, ...] = ("hb-mtrl", "uninformed", "pooled")


# ------------------------------------------------------------------------------------ planning


def plan(
    maze: TabularMaze,
    weights: FloatArray,
    goal: int,
    min_cost: float = 1e-3,
    edges: tuple[IntArray, IntArray] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Solve the sampled MDP (w, goal): returns (R̂ per cell, V per cell)."""
    reward = np.minimum(maze.expected_reward(weights), -min_cost)
    return reward, shortest_path_values(maze.next_state, -reward, goal, edges)


def greedy_action(next_state: IntArray, reward: FloatArray, values: FloatArray, cell: int) -> int:
    """argmax_a R̂(s′) + V(s′) from ``cell`` (ties: the first action)."""
    nxt = next_state[cell]
    return int(np.argmax(reward[nxt] + values[nxt]))


# ------------------------------------------------------------------------------------- agent


def prior_for(
    distribution: MTRLTaskDistribution, alpha_shape: float = 1.0, alpha_rate: float = 1.0
) -> ClassPrior:
    """G0 over M̂ matched to the generator's hyper-prior (the thesis uses the same NIW).

    The colour weights get :meth:`ClassPrior.from_niw` of the generator's NIW; in domain 2
    the goal's (row, col) follow: class means N(centre, size²/12) (the spread of a uniform
    class centre), per-axis variances Inv-Gamma(3, 2·goal_spread²) as in the generator.
    """
    d = distribution
    names = [
        f"{pos}_c{j}"
        for pos in ("current", "up", "down", "left", "right")
        for j in range(d.n_colors)
    ]
    prior = ClassPrior.from_niw(
        d.dim, d.mean_loc, d.kappa, d.iw_scale, d.iw_dof, alpha_shape, alpha_rate, names
    )
    if d.domain == 1:
        return prior
    goal = ClassPrior(
        mean_loc=np.full(2, (d.size - 1) / 2.0),
        mean_scale=np.full(2, d.size / np.sqrt(12.0)),
        var_shape=np.full(2, 3.0),
        var_rate=np.full(2, 2.0 * d.goal_spread**2),
        alpha_shape=alpha_shape,
        alpha_rate=alpha_rate,
        names=("goal_row", "goal_col"),
    )
    return prior.concat(goal)


@dataclass(frozen=True)
class AgentSettings:
    """Settings of the alg. 3 agent inside a task."""

    k: int = 10
    """Steps acted greedily on one sampled MDP before the next sample (alg. 3, line 7)."""
    episodes: int = 10
    """Episodes per task (the inner loop's stopping rule: a fixed budget)."""
    max_steps: int = 5000
    """Step cap of one episode (truncation; not in the thesis)."""
    aux_classes: int = 3
    """m, auxiliary classes drawn from G0 for new_class="auxiliary" (alg. 5); 0: no new class."""
    new_class: NewClass = "predictive"
    """The new-class candidate: G0's predictive with weight α/(N+α) (sec. 3.5's "no worse
    than G0"), or alg. 5's m auxiliary draws kept for the task (``Hierarchy.candidates``)."""
    class_rule: Literal["sample", "map"] = "sample"
    """How the class of the sampled MDP is chosen: drawn from Pr(c|O) (Thompson sampling),
    or its mode, "map" — the thesis's rule (sec. 3.5: "the algorithm selects the most
    probable class assignment c, and then samples an MDP from class c"), which the thesis
    figures use."""

    def __post_init__(self) -> None:
        for name in ("k", "episodes", "max_steps"):
            check_positive_int(name, getattr(self, name))
        check_integer("aux_classes", self.aux_classes, 0)
        if self.new_class not in ("predictive", "auxiliary"):
            raise ValueError(
                f"new_class must be 'predictive' or 'auxiliary', got {self.new_class!r}"
            )
        if self.class_rule not in ("sample", "map"):
            raise ValueError(f"class_rule must be 'sample' or 'map', got {self.class_rule!r}")


@dataclass(frozen=True)
class TaskOutcome:
    """What the agent did in one task.

    Attributes:
        returns: total (noisy) reward of each episode.
        expected_returns: Σ w·q(s′) of each episode's path (noise-free, for optimality).
        steps: steps of each episode.
        optimal: the expected return of the least-cost path.
        estimate: M̂ (w's posterior mean from the task's data under G0's predictive; in
            domain 2 followed by the goal's (row, col)).
        class_probabilities: Pr(c | O) at the end of the task over the candidate classes.
        measurement, measurement_var: what the task's own data say about M̂, with G0's
            prior removed (:meth:`TaskPosterior.measurement`), and its variance V; in
            domain 2 followed by the goal's (row, col): the goal cell with V = 0 once found,
            else the mean and variance of the unvisited cells' coordinates (the goal is one
            of them, with equal likelihood). The data of the measurement-error hierarchy.
    """

    returns: FloatArray
    expected_returns: FloatArray
    steps: IntArray
    optimal: float
    estimate: FloatArray
    class_probabilities: FloatArray
    measurement: FloatArray | None = None
    measurement_var: FloatArray | None = None

    def steps_to_optimal(self, tolerance: float = 0.02) -> int | None:
        """Steps taken before the first episode within ``tolerance`` (relative) of the optimum."""
        ok = self.expected_returns >= self.optimal - tolerance * abs(self.optimal)
        if not ok.any():
            return None
        first = int(np.argmax(ok))
        return int(self.steps[: first + 1].sum())


def run_task(
    task: MazeTask,
    hierarchy: Hierarchy,
    settings: AgentSettings,
    rng: np.random.Generator,
    domain: int,
) -> TaskOutcome:
    """Algorithm 3's inner loop (lines 3–9) in one task with Ψ̂ fixed."""
    maze = task.maze
    mean_reward = maze.expected_reward(task.weights)
    posterior = TaskPosterior(
        hierarchy,
        task.sigma,
        rng,
        size=maze.size,
        start=maze.start,
        goal_dims=domain == 2,
    )
    # M̂_i is estimated from the task's own data under G0's predictive, not under Ψ̂: a
    # posterior mean under Ψ̂ shrinks the directions the paths never excite towards the class
    # the agent believed in, and the refit then sees tasks as more alike than they are (in
    # domain 1 that merged classes; with G0 the estimates separate the classes).
    single_task = TaskPosterior(
        Hierarchy.uninformed(hierarchy.prior),
        task.sigma,
        rng,
        size=maze.size,
        start=maze.start,
        goal_dims=domain == 2,
    )
    edges = reverse_graph(maze.next_state)
    goal_found = domain == 1
    returns, expected, steps = [], [], []
    for _ in range(settings.episodes):
        cell, total, total_expected, t = maze.start, 0.0, 0.0, 0
        while t < settings.max_steps and cell != maze.goal:
            # Sample an MDP from Pr(M | O, Ψ̂): class, then w and the goal (alg. 3, line 5).
            c = posterior.choose_class(rng, settings.class_rule)
            w = posterior.sample_weights(c, rng)
            goal = (
                maze.goal
                if goal_found
                else int(rng.choice(maze.n_states, p=posterior.goal_posterior(c)))
            )
            reward, values = plan(maze, w, goal, edges=edges)  # line 6
            entered = []
            for _ in range(min(settings.k, settings.max_steps - t)):  # line 7
                cell = int(
                    maze.next_state[cell, greedy_action(maze.next_state, reward, values, cell)]
                )
                entered.append(cell)
                if cell == maze.goal or cell == goal:
                    break
            cells = np.array(entered, dtype=np.int64)
            r = mean_reward[cells] + task.sigma * rng.standard_normal(len(cells))
            posterior.observe(maze.features[cells], r, cells)  # line 8
            single_task.observe(maze.features[cells], r)
            total += float(r.sum())
            total_expected += float(mean_reward[cells].sum())
            t += len(cells)
        goal_found = goal_found or cell == maze.goal
        returns.append(total)
        expected.append(total_expected)
        steps.append(t)
    estimate = single_task.estimate()
    measurement, measurement_var = single_task.measurement()
    if domain == 2:
        goal_cell = (
            maze.goal
            if goal_found
            else int(
                np.argmax(posterior.goal_posterior(int(np.argmax(posterior.class_probabilities()))))
            )
        )
        estimate = np.concatenate([estimate, maze.coordinates(goal_cell).astype(float)])
        if goal_found:
            goal_value, goal_var = maze.coordinates(maze.goal).astype(float), np.zeros(2)
        else:
            unvisited = maze.coordinates(np.flatnonzero(~single_task.visited)).astype(float)
            goal_value, goal_var = unvisited.mean(axis=0), unvisited.var(axis=0)
        measurement = np.concatenate([measurement, goal_value])
        measurement_var = np.concatenate([measurement_var, goal_var])
    return TaskOutcome(
        returns=np.array(returns),
        expected_returns=np.array(expected),
        steps=np.array(steps, dtype=np.int64),
        optimal=optimal_return(task),
        estimate=estimate,
        class_probabilities=posterior.class_probabilities(),
        measurement=measurement,
        measurement_var=measurement_var,
    )


@dataclass
class MTRLLearner:
    """Algorithm 3's outer loop: tasks in sequence, the hierarchy refitted after each.

    Args:
        agent: ``hb-mtrl``, ``uninformed`` or ``pooled``.
        prior: G0 over M̂ (w, and in domain 2 the goal's (row, col)).
        domain: 1 or 2.
        settings: the agent's in-task settings.
        truncation, draws, tune, chains, sampler: the hb-mtrl fit
            (:class:`~bayesrl.inference.mdp_mixture.MixtureFitter`, whose defaults these are).
        refit_every: refit after every this many tasks (1: after each task, as alg. 3).
        class_params: a class of Ψ̂ as the HPD draw's partition with each class's mean and
            variance integrated over every posterior draw ("posterior", the default), as the
            HPD draw's parameters plugged in ("draw", the thesis's), or as its predictive
            with the mean integrated out ("predictive"; :meth:`Hierarchy.from_draw`).
            "posterior" lowered the first test episode's cost after 10 training tasks in
            9 of 10 runs of fig. 3.5's settings (docs/decisions.md, "Claims 3d and 3e at
            the thesis's scale").
        measurement_error: fit the hierarchy to what each task measured, with its variance
            (``TaskOutcome.measurement``, a measurement-error model,
            :func:`~bayesrl.models.mdp_mixture.build_mdp_mixture`), instead of the thesis's
            posterior means M̂ taken as exact. What it adds: a weight a training task barely
            excited enters with a large variance, where its M̂ sits at G0's mean as if
            measured there, narrowing the class about a value no task observed.
    """

    agent: str
    prior: ClassPrior
    domain: int
    settings: AgentSettings
    truncation: int = 10
    draws: int = 300
    tune: int = 200
    chains: int = 2
    sampler: Assignments = "marginal"
    refit_every: int = 1
    class_params: ClassParams = "posterior"
    measurement_error: bool = False
    estimates: list[FloatArray] = field(default_factory=list)
    measurements: list[FloatArray] = field(default_factory=list)
    measurement_vars: list[FloatArray] = field(default_factory=list)
    idata: az.InferenceData | None = None
    hierarchy: Hierarchy = field(init=False)
    _fitter: MixtureFitter | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.agent not in AGENTS:
            raise ValueError(f"agent must be one of {', '.join(AGENTS)}, got {self.agent!r}")
        if self.domain not in (1, 2):
            raise ValueError(f"domain must be 1 or 2, got {self.domain!r}")
        self.hierarchy = Hierarchy.uninformed(self.prior)

    @property
    def model(self) -> Any:
        """The hierarchy's ``pm.Model`` (None before the first hb-mtrl refit)."""
        return None if self._fitter is None else self._fitter.model

    def learn(self, task: MazeTask, rng: np.random.Generator) -> TaskOutcome:
        """Run one training task with the current Ψ̂, store M̂_i, refit (alg. 3, lines 2–10)."""
        outcome = run_task(task, self.hierarchy, self.settings, rng, self.domain)
        if self.agent == "uninformed":
            return outcome
        self.estimates.append(outcome.estimate)
        if outcome.measurement is not None and outcome.measurement_var is not None:
            self.measurements.append(outcome.measurement)
            self.measurement_vars.append(outcome.measurement_var)
        if len(self.estimates) % self.refit_every == 0:
            self.refit(int(rng.integers(2**31)))
        return outcome

    def fit_data(self) -> tuple[FloatArray, FloatArray | None]:
        """The hierarchy's data: the estimates M̂ and ``None``, or, with
        ``measurement_error``, the measurements and their variances V."""
        if not self.measurement_error:
            return np.array(self.estimates), None
        if len(self.measurements) != len(self.estimates):
            raise ValueError(
                "measurement_error needs each task's measurement (TaskOutcome.measurement); "
                f"{len(self.estimates) - len(self.measurements)} of the stored tasks have none"
            )
        return np.array(self.measurements), np.array(self.measurement_vars)

    def refit(self, seed: int) -> None:
        """Ψ̂ from the stored estimates: the HPD draw (hb-mtrl) or the pooled class."""
        if self.agent == "pooled":
            self.hierarchy = Hierarchy.pooled(np.array(self.estimates), self.prior)
            return
        y, noise = self.fit_data()
        if self._fitter is None:
            self._fitter = MixtureFitter(
                self.prior,
                self.truncation,
                self.sampler,
                draws=self.draws,
                tune=self.tune,
                chains=self.chains,
            )
        self.idata = self._fitter.fit(y, seed, estimate_var=noise)
        self.hierarchy = Hierarchy.from_draw(
            self.idata,
            y,
            hpd_draw(self.idata, self._fitter.model),
            self.prior,
            self.settings.aux_classes,
            self.settings.new_class,
            self.class_params,
            estimate_var=noise,
        )

    def evaluate(
        self, tasks: Sequence[MazeTask], rng: np.random.Generator, episodes: int | None = None
    ) -> list[TaskOutcome]:
        """Run test tasks with Ψ̂ fixed (no estimates stored, no refit)."""
        settings = self.settings
        if episodes is not None:
            settings = AgentSettings(
                k=settings.k,
                episodes=episodes,
                max_steps=settings.max_steps,
                aux_classes=settings.aux_classes,
                new_class=settings.new_class,
                class_rule=settings.class_rule,
            )
        return [run_task(t, self.hierarchy, settings, rng, self.domain) for t in tasks]

    def classes_found(self, rng: np.random.Generator) -> int | None:
        """Posterior mode of the number of occupied classes (hb-mtrl), 1 (pooled), None."""
        if self.agent == "pooled":
            return 1 if self.estimates else None
        if self.idata is None:
            return None
        probs = assignment_probabilities(self.idata, *self.fit_data())
        return posterior_mode(occupied_classes(probs, rng))
