"""Speed of the ch. 3 MTRL agent: per-step decisions, hierarchy refits, and the two samplers.

1. Decision time on 30 × 30 (domain 2, 8 colours: D = 40 colour weights + the goal): one
   "sample an MDP + solve it" of alg. 3 (lines 5–6) — class from the exact class posterior
   over 4 classes + 3 auxiliary ones after 200 observed steps, w from its conjugate
   posterior, the goal from the goal posterior, Dijkstra on the 900-cell graph, the greedy
   action. Value iteration (γ = 1, from V = 0, and warm-started from the previous decision's
   V) is timed on the same sampled MDPs for comparison. Target: ≤ 1 ms.
2. The sampler comparison on 50 tasks of 4 classes (D = 40): marginalised NUTS against the
   explicit ``CategoricalGibbsMetropolis`` + NUTS compound step, both at the fitter's
   defaults (chains, draws, tune, target acceptance) and from the same jittered start
   partition, side by side in this process. Per sampler, the second fit (the first
   compiles; the explicit step compiles on every fit, which its seconds include): accuracy
   (adjusted Rand index of Ψ̂ against the true classes, posterior mode of the occupied
   classes), wall and CPU seconds, leapfrog steps after tuning, bulk ESS of α and ESS per
   second, the label-invariant R-hats (:func:`~bayesrl.inference.mdp_mixture.convergence`)
   and the divergences.
3. The default fitter's compile time (model build + ``pm.NUTS``, which compiles logp and its
   gradient), then its refit time after compilation (``MixtureFitter.fit`` at its defaults)
   on 10, 50 and 200 tasks drawn from the generator (D = 40), with the label-invariant
   R-hats and divergences of each refit. Target: 50 tasks ≤ 5 s with R-hat ≤ 1.01 for α, the
   number of occupied classes and every task pair's co-assignment, and no divergence.

Every timing prints the load average beside it (the machine is shared), and fits print the
process's CPU seconds too: on a loaded machine wall time counts other jobs' turns on the
cores. The last line is the refit's wall time at 50 tasks.

Run: ``.venv/bin/python benchmarks/bench_mtrl.py``.
"""

from __future__ import annotations

import logging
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
    convergence,
    hpd_draw,
    occupied_classes,
    posterior_mode,
)
from bayesrl.inference.task_posterior import TaskPosterior
from bayesrl.models.mdp_mixture import Assignments, ClassPrior, build_mdp_mixture
from bayesrl.policies.mtrl import greedy_action, plan, prior_for

N_DECISIONS = 300


def load() -> str:
    """The 1-minute load average, printed beside every timing."""
    return f"load {os.getloadavg()[0]:.1f}"


def timed_fit(
    fitter: MixtureFitter, estimates: np.ndarray, seed: int
) -> tuple[az.InferenceData, float]:
    """``fitter.fit`` and the CPU seconds this process spent in it.

    On a loaded machine wall time counts the other jobs' turns on the cores; the process's
    CPU time is close to what the wall time is on a quiet one (PyMC samples single-threaded).
    """
    start = time.process_time()
    idata = fitter.fit(estimates, seed)
    return idata, time.process_time() - start


def fit_summary(
    fitter: MixtureFitter,
    idata: az.InferenceData,
    cpu_seconds: float,
    estimates: np.ndarray,
    seed: int,
) -> dict[str, float]:
    """Wall and CPU seconds, draw-phase leapfrog steps, α's bulk ESS per wall second, the
    label-invariant R-hats, divergences."""
    check = convergence(idata, estimates, np.random.default_rng(seed))
    stats = idata["sample_stats"]
    steps = stats["n_steps"] if "n_steps" in stats else None
    return {
        "seconds": fitter.last_wall_time,
        "cpu_seconds": cpu_seconds,
        "steps": float(steps.sum()) if steps is not None else float("nan"),
        "ess_alpha": check.ess_alpha,
        "ess_per_second": check.ess_alpha / fitter.last_wall_time,
        **{f"rhat_{k}": v for k, v in check.rhat.items()},
        "divergences": float(check.divergences),
    }


def compare_samplers(
    estimates: np.ndarray, truth: Sequence[int], prior: ClassPrior, seed: int = 0
) -> dict[str, dict[str, float]]:
    """Marginalised NUTS against the explicit compound step on the same data and start.

    Both at :class:`MixtureFitter`'s defaults; per sampler, the second fit's
    :func:`fit_summary` with the adjusted Rand index of Ψ̂'s assignments against the true
    classes and the posterior mode of the number of occupied classes.
    """
    out: dict[str, dict[str, float]] = {}
    samplers: tuple[Assignments, ...] = ("marginal", "explicit")
    for assignments in samplers:
        fitter = MixtureFitter(prior, assignments=assignments)
        fitter.fit(estimates, seed)  # compiles
        idata, cpu = timed_fit(fitter, estimates, seed + 1)
        probs = assignment_probabilities(idata, estimates)
        best = hpd_draw(idata, fitter.model)
        rng = np.random.default_rng(seed)
        out[assignments] = {
            "ari": adjusted_rand_index(truth, probs[best].argmax(-1)),
            "classes_found": float(posterior_mode(occupied_classes(probs, rng))),
            **fit_summary(fitter, idata, cpu, estimates, seed),
            "load": os.getloadavg()[0],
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


def refit_times() -> tuple[float, dict[int, dict[str, float]]]:
    """Compile seconds of the default fitter, then its refits' :func:`fit_summary` by size."""
    dist = MTRLTaskDistribution(domain=1, size=20, n_colors=8, n_classes=4, seed=1)
    prior = prior_for(dist)
    tasks = dist.sample_tasks(200, np.random.default_rng(1))
    y = np.array([t.weights for t in tasks])
    fitter = MixtureFitter(prior)
    start = time.perf_counter()
    fitter.model = build_mdp_mixture(y[:10], prior, fitter.truncation)
    with fitter.model:
        fitter._step = pm.NUTS(target_accept=fitter.target_accept)
    compile_seconds = time.perf_counter() - start
    fitter.fit(y[:10], seed=0)  # warm-up: the first pm.sample also builds the trace functions
    out = {}
    for n in (10, 200, 50):
        idata, cpu = timed_fit(fitter, y[:n], n)
        out[n] = {**fit_summary(fitter, idata, cpu, y[:n], n), "load": os.getloadavg()[0]}
    return compile_seconds, out


def rhats(row: dict[str, float]) -> str:
    return (
        f"R-hat alpha {row['rhat_alpha']:.4f}, occupied classes "
        f"{row['rhat_occupied_classes']:.4f}, co-assignment (max over pairs) "
        f"{row['rhat_coassigned']:.4f}; ESS alpha {row['ess_alpha']:.0f}; "
        f"divergences {row['divergences']:.0f}"
    )


def main() -> None:
    warnings.filterwarnings("ignore")
    logging.getLogger("pymc").setLevel(logging.ERROR)
    print(f"{os.cpu_count()} cores, {load()}")
    decision, vi_cold, vi_warm = decision_times()
    print(
        f"decision (sample class, w, goal + Dijkstra + greedy action), 30x30: "
        f"{decision:.2f} ms ({load()})"
    )
    print(
        f"value iteration on the same sampled MDPs: cold {vi_cold:.1f} ms, "
        f"warm-started {vi_warm:.1f} ms"
    )
    dist = MTRLTaskDistribution(domain=1, size=20, n_colors=8, n_classes=4, seed=2)
    defaults = MixtureFitter(prior_for(dist))
    budget = (
        f"{defaults.chains} chains x ({defaults.tune} tune + {defaults.draws} draws), "
        f"target accept {defaults.target_accept}"
    )
    tasks = dist.sample_tasks(50, np.random.default_rng(2))
    comparison = compare_samplers(
        np.array([t.weights for t in tasks]), [t.true_class for t in tasks], prior_for(dist)
    )
    print(f"sampler comparison, 50 tasks of 4 classes, {budget}:")
    print(
        f"{'sampler':<10}{'ARI':>6}{'classes':>8}{'s':>7}{'cpu s':>7}{'steps':>8}{'ESS(a)':>8}"
        f"{'ESS/s':>7}{'Rh(a)':>8}{'Rh(K)':>8}{'Rh(co)':>8}{'div':>5}{'load':>6}"
    )
    for name, row in comparison.items():
        print(
            f"{name:<10}{row['ari']:>6.2f}{row['classes_found']:>8.0f}{row['seconds']:>7.1f}"
            f"{row['cpu_seconds']:>7.1f}"
            f"{row['steps']:>8.0f}{row['ess_alpha']:>8.0f}{row['ess_per_second']:>7.1f}"
            f"{row['rhat_alpha']:>8.4f}{row['rhat_occupied_classes']:>8.4f}"
            f"{row['rhat_coassigned']:>8.4f}{row['divergences']:>5.0f}{row['load']:>6.1f}"
        )
    marginal, explicit = comparison["marginal"], comparison["explicit"]
    ratio = marginal["ess_per_second"] / explicit["ess_per_second"]
    cpu_ratio = (marginal["ess_alpha"] / marginal["cpu_seconds"]) / (
        explicit["ess_alpha"] / explicit["cpu_seconds"]
    )
    print(f"marginal/explicit ESS(alpha) per second = {ratio:.2f} (per cpu second {cpu_ratio:.2f})")
    compile_seconds, refits = refit_times()
    print(f"compile (model + NUTS logp/gradient): {compile_seconds:.1f} s ({load()})")
    for n in sorted(refits):
        row = refits[n]
        print(
            f"refit after compilation, {n:>3} tasks ({budget}): {row['seconds']:.1f} s "
            f"(cpu {row['cpu_seconds']:.1f} s, load {row['load']:.1f}), "
            f"{row['steps']:.0f} leapfrog steps after tuning; {rhats(row)}"
        )
    print(f"bench_mtrl: decision ms on 30x30 = {decision:.2f}")
    print(f"bench_mtrl: refit seconds at 50 tasks = {refits[50]['seconds']:.2f}")


if __name__ == "__main__":
    main()
