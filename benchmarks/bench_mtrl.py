"""Speed of the ch. 3 MTRL agent: per-step decisions, hierarchy refits, and the two samplers.

1. Decision time on 30 × 30 (domain 2, 8 colours: D = 40 colour weights + the goal): one
   "sample an MDP + solve it" of alg. 3 (lines 5–6) — class from the exact class posterior
   over 4 classes + 3 auxiliary ones after 200 observed steps, w from its conjugate
   posterior, the goal from the goal posterior, Dijkstra on the 900-cell graph, the greedy
   action. Value iteration (γ = 1, from V = 0, and warm-started from the previous decision's
   V) is timed on the same sampled MDPs for comparison. Target: < 5 ms.
2. The marginalised model's compile time (model build + ``pm.NUTS``, which compiles logp and
   its gradient), then its refit time after compilation (``MixtureFitter.fit``:
   ``pm.sample`` with the experiment's defaults, 200 tune + 200 draws, one chain) on 10, 50
   and 200 tasks drawn from the generator (D = 40). Target: 50 tasks < 20 s. (The explicit
   sampler, the experiments' default, recompiles its compound step on every fit; its time
   at 50 tasks is the "s" column of part 3.)
3. The sampler comparison of the issue on the same 50 tasks: marginalised NUTS against the
   explicit ``CategoricalGibbsMetropolis`` + NUTS compound step, both from the same start
   partition: adjusted Rand index of Ψ̂ against the true classes, posterior mode of the
   occupied classes, wall time of a second fit, min bulk ESS per second of α and lp.

Timings share the machine with whatever else runs; the header prints the load average.
The last line is the decision time.

Run: ``.venv/bin/python benchmarks/bench_mtrl.py``.
"""

from __future__ import annotations

import os
import statistics
import time
import warnings
from collections.abc import Sequence

import arviz as az
import numpy as np
import pymc as pm

from bayesrl.envs.colored_maze import MTRLTaskDistribution, reverse_graph, value_iteration
from bayesrl.inference.mdp_mixture import (
    Hierarchy,
    MixtureFitter,
    adjusted_rand_index,
    assignment_probabilities,
    hpd_draw,
    occupied_classes,
    posterior_mode,
)
from bayesrl.inference.task_posterior import TaskPosterior
from bayesrl.models.mdp_mixture import Assignments, ClassPrior, build_mdp_mixture
from bayesrl.policies.mtrl import greedy_action, plan, prior_for

N_DECISIONS = 300


def compare_samplers(
    estimates: np.ndarray,
    truth: Sequence[int],
    prior: ClassPrior,
    truncation: int = 10,
    draws: int = 300,
    tune: int = 300,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """Marginalised NUTS against the explicit compound step on the same data and start.

    Per sampler: the adjusted Rand index of Ψ̂'s assignments against the true classes, the
    posterior mode of the number of occupied classes, wall time of the second fit (after
    compilation), and the bulk ESS per second of the label-invariant quantities α and lp
    (their minimum).
    """
    out: dict[str, dict[str, float]] = {}
    samplers: tuple[Assignments, ...] = ("marginal", "explicit")
    for assignments in samplers:
        fitter = MixtureFitter(prior, truncation, assignments, draws=draws, tune=tune)
        fitter.fit(estimates, seed)  # compiles
        idata = fitter.fit(estimates, seed + 1)
        probs = assignment_probabilities(idata, estimates)
        best = hpd_draw(idata)
        ess = az.ess(idata.posterior[["alpha"]])["alpha"].item()
        ess_lp = az.ess(idata.sample_stats[["lp"]])["lp"].item()
        rng = np.random.default_rng(seed)
        out[assignments] = {
            "ari": adjusted_rand_index(truth, probs[best].argmax(-1)),
            "classes_found": float(posterior_mode(occupied_classes(probs, rng))),
            "seconds": fitter.last_wall_time,
            "ess_per_second": min(ess, ess_lp) / fitter.last_wall_time,
        }
    return out


def decision_times() -> tuple[float, float, float]:
    """Median ms of one decision (Dijkstra), of cold VI and of warm-started VI."""
    dist = MTRLTaskDistribution(domain=2, size=30, n_colors=8, n_classes=4, seed=0)
    prior = prior_for(dist)
    rng = np.random.default_rng(0)
    train = dist.sample_tasks(40, rng)
    estimates = np.array(
        [np.concatenate([t.weights, t.maze.coordinates(t.maze.goal)]) for t in train]
    )
    labels = np.array([t.true_class for t in train])
    classes = np.unique(labels)
    hierarchy = Hierarchy(
        means=np.array([estimates[labels == c].mean(0) for c in classes]),
        variances=np.array([estimates[labels == c].var(0) + 1e-4 for c in classes]),
        counts=np.array([np.sum(labels == c) for c in classes], dtype=float),
        alpha=1.0,
        prior=prior,
        aux_classes=3,
    )
    task = dist.sample_tasks(1, rng)[0]
    maze = task.maze
    posterior = TaskPosterior(hierarchy, task.sigma, rng, size=30, start=maze.start, goal_dims=True)
    cells = rng.integers(0, maze.n_states, size=200)
    posterior.observe(maze.features[cells], maze.expected_reward(task.weights)[cells], cells)
    edges = reverse_graph(maze.next_state)
    times, sampled = [], []
    for i in range(N_DECISIONS):
        posterior.observe(maze.features[cells[i % 200]][None], np.array([-2.0]))  # fresh cache
        start = time.perf_counter()
        c = posterior.choose_class(rng)
        w = posterior.sample_weights(c, rng)
        goal = int(rng.choice(maze.n_states, p=posterior.goal_posterior(c)))
        reward, values = plan(maze, w, goal, edges=edges)
        greedy_action(maze.next_state, reward, values, maze.start)
        times.append(time.perf_counter() - start)
        sampled.append((reward, goal))
    vi_cold, vi_warm, previous = [], [], None
    for reward, goal in sampled[:50]:
        start = time.perf_counter()
        v = value_iteration(maze.next_state, reward, goal)
        vi_cold.append(time.perf_counter() - start)
        start = time.perf_counter()
        value_iteration(maze.next_state, reward, goal, values=previous)
        vi_warm.append(time.perf_counter() - start)
        previous = v
    return tuple(1e3 * statistics.median(t) for t in (times, vi_cold, vi_warm))  # type: ignore[return-value]


def refit_times() -> tuple[float, dict[int, float]]:
    dist = MTRLTaskDistribution(domain=1, size=20, n_colors=8, n_classes=4, seed=1)
    prior = prior_for(dist)
    tasks = dist.sample_tasks(200, np.random.default_rng(1))
    y = np.array([t.weights for t in tasks])
    start = time.perf_counter()
    fitter = MixtureFitter(prior, truncation=10, assignments="marginal", draws=200, tune=200)
    fitter.model = build_mdp_mixture(y[:10], prior, 10)
    with fitter.model:
        fitter._step = pm.NUTS()
    compile_seconds = time.perf_counter() - start
    fitter.fit(y[:10], seed=0)  # warm-up: the first pm.sample also builds the trace functions
    out = {}
    for n in (10, 50, 200):
        fitter.fit(y[:n], seed=n)
        out[n] = fitter.last_wall_time
    return compile_seconds, out


def main() -> None:
    warnings.filterwarnings("ignore")
    print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    decision, vi_cold, vi_warm = decision_times()
    print(f"decision (sample class, w, goal + Dijkstra + greedy action), 30x30: {decision:.2f} ms")
    print(
        f"value iteration on the same sampled MDPs: cold {vi_cold:.1f} ms, "
        f"warm-started {vi_warm:.1f} ms"
    )
    compile_seconds, refits = refit_times()
    print(f"compile (model + NUTS logp/gradient): {compile_seconds:.1f} s")
    for n, seconds in refits.items():
        print(f"refit after compilation, {n:>3} tasks (200 tune + 200 draws): {seconds:.1f} s")
    dist = MTRLTaskDistribution(domain=1, size=20, n_colors=8, n_classes=4, seed=2)
    tasks = dist.sample_tasks(50, np.random.default_rng(2))
    comparison = compare_samplers(
        np.array([t.weights for t in tasks]),
        [t.true_class for t in tasks],
        prior_for(dist),
        truncation=10,
        draws=200,
        tune=200,
    )
    print(f"{'sampler (50 tasks, 4 classes)':<32}{'ARI':>6}{'classes':>9}{'s':>8}{'ESS/s':>8}")
    for name, row in comparison.items():
        print(
            f"{name:<32}{row['ari']:>6.2f}{row['classes_found']:>9.0f}"
            f"{row['seconds']:>8.1f}{row['ess_per_second']:>8.2f}"
        )
    print(f"bench_mtrl: decision ms on 30x30 = {decision:.2f}")


if __name__ == "__main__":
    main()
