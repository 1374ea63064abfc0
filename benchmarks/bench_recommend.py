"""BO's kept policy (``bo.recommend``): the highest observed return against the highest GP mean.

BOA and MBOA evaluate each policy on one episode. Under ``recommend="observed"`` (the
default, the thesis's η_max) the search keeps the policy of highest η̂; among many near-equal
policies that is the luckiest episode more than the best policy, and the curves after
``bo.max_policies`` are that policy's return on fresh episodes. ``posterior-mean`` keeps the
evaluated policy of highest posterior mean instead. The choice does not change the search
(the same policies are evaluated, in the same order), so one search gives both picks.

Each scenario runs one full cell's search (a figure's settings, seed 0, the given run) with
``recommend="posterior-mean"``, records every evaluated policy and its return, and then
values both picks on the same ``EVAL_EPISODES`` seeded fresh episodes. It
prints per scenario: each pick's index among the evaluated policies, its estimate (the
observed return, or the posterior mean), its fresh-episode mean with the standard error,
and the search's wall time with the load average.

- ``mountain-car-both``: fig5.4's MBOA-hand, run 0, ``bo.acq.cma_start=both``, where the
  committed cell's final (−131.9) fell below the ``random`` start's (−123.9);
- ``mountain-car``: the same cell under the default ``cma_start=random``;
- ``mountain-car-both-run1``, ``mountain-car-run1``: run 1 of each (committed finals −149.7
  under ``both``, −124.7 under ``random``);
- ``cartpole-both``: fig5.6's MBOA, run 1, ``cma_start=both``.

Run: ``.venv/bin/python benchmarks/bench_recommend.py [scenario ...]`` (or ``make bench``;
one process; each scenario is one cell's search, 5–20 min).
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np
import torch

from _figure_cell import check_scenarios, figure_cell

#: scenario: (figure, algorithm, run, cma_start)
SCENARIOS: dict[str, tuple[str, str, int, str]] = {
    "mountain-car-both": ("fig5.4", "mboa-hand", 0, "both"),
    "mountain-car": ("fig5.4", "mboa-hand", 0, "random"),
    "mountain-car-both-run1": ("fig5.4", "mboa-hand", 1, "both"),
    "mountain-car-run1": ("fig5.4", "mboa-hand", 1, "random"),
    "cartpole-both": ("fig5.6", "mboa", 1, "both"),
}
#: Fresh episodes each pick is valued on.
EVAL_EPISODES = 200


def picks(scenario: str) -> dict[str, Any]:
    """The two picks of one search: index, estimate, fresh mean and its standard error."""
    from bayesrl.envs.rollout import evaluate
    from bayesrl.experiments.runner import one_blas_thread
    from bayesrl.models.policy import parametric_controller
    from bayesrl.policies import learners

    figure, algorithm, run, cma_start = SCENARIOS[scenario]
    _, learner, settings, problem, learn_rng = figure_cell(
        figure, algorithm, run, {"bo.acq.cma_start": cma_start, "bo.recommend": "posterior-mean"}
    )
    evaluated: list[np.ndarray] = []
    kept: list[np.ndarray] = []
    real_run, real_keep = problem.run_policies, learners.Incumbent.keep

    def recording_run(thetas: np.ndarray, rng: np.random.Generator) -> Any:
        evaluated.extend(np.array(thetas))
        return real_run(thetas, rng)

    def recording_keep(self: Any, count: int, theta: np.ndarray, estimate: float) -> Any:
        kept.append(np.array(theta))
        return real_keep(self, count, theta, estimate)

    object.__setattr__(problem, "run_policies", recording_run)
    learners.Incumbent.keep = recording_keep  # type: ignore[method-assign]
    start = time.perf_counter()
    try:
        with one_blas_thread():
            last = list(learner(problem, settings, learn_rng))[-1]
    finally:
        learners.Incumbent.keep = real_keep  # type: ignore[method-assign]
    wall = time.perf_counter() - start
    assert last.info is not None
    returns = np.asarray(problem.core.returns, dtype=float)  # one episode per policy
    thetas = np.asarray(evaluated)
    observed = int(np.argmax(returns))  # the first of equal maxima, as Incumbent keeps it
    mean_pick = next(i for i, theta in enumerate(thetas) if np.array_equal(theta, kept[-1]))
    core = problem.core.core  # the ExperienceRecorder's own core: fresh episodes
    out: dict[str, Any] = {"wall": wall, "policies": len(thetas)}
    for name, index, estimate in (
        ("observed", observed, float(returns[observed])),
        ("posterior-mean", mean_pick, float(last.info["incumbent_estimate"])),
    ):
        controller = parametric_controller(problem.policy, thetas[index], core)
        values = [  # common random numbers: one pick, one value
            evaluate(core, controller, 1, rng, problem.max_steps, problem.gamma)
            for rng in np.random.default_rng(run).spawn(EVAL_EPISODES)
        ]
        error = float(np.std(values, ddof=1) / np.sqrt(len(values)))
        out[name] = (index, estimate, float(np.mean(values)), error)
    return out


def main(scenarios: list[str]) -> None:
    check_scenarios(scenarios, SCENARIOS)
    torch.set_num_threads(1)
    for scenario in scenarios:
        result = picks(scenario)
        for name in ("observed", "posterior-mean"):
            index, estimate, fresh, se = result[name]
            print(
                f"{scenario}  recommend={name:14s}  policy {index:3d}/{result['policies']}  "
                f"estimate {estimate:8.1f}  fresh mean {fresh:8.1f} ± {se:.1f} "
                f"({EVAL_EPISODES} episodes)",
                flush=True,
            )
        print(
            f"{scenario}  search wall {result['wall']:.0f} s  load {os.getloadavg()[0]:.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main(sys.argv[1:] or list(SCENARIOS))
