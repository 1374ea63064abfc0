"""MBOA: where CMA-ES starts (``bo.acq.cma_start``), random against best against both.

MBOA's acquisition is maximised by CMA-ES (its model-based mean has no gradient). Under the
default ``cma_start="random"`` CMA-ES starts at a uniform point of [−0.5, 0.5]^d; far from
the data log EI is a plateau, and on the cart-pole the search stays on it. ``best`` starts
at the best evaluated or Sobol point; ``both`` runs both searches and keeps the higher.
This script runs two scenarios under each setting:

- ``cartpole``: MBOA's first 30 episodes of fig5.6's cart-pole (its config, seed 0, run 1),
  where ``random`` chose below the best evaluated policy;
- ``mountain-car``: MBOA-hand's first 16 episodes of fig5.4's mountain car (seed 0, run 0),
  where ``best`` kept the search beside the failed policies it started from.

It logs at every BO iteration the log EI of the policy CMA-ES chose, the best log EI among
the policies evaluated so far (their model-based means are cached, so scoring them is
free), and the return the chosen policy then obtained; and prints, per scenario and
setting: the iterations whose choice scored below the best evaluated policy, the returns
that reached the figure's solved return, the mean return, the first episode from which
every return reached it, and the wall time with the load average. Last, per scenario, the
ratio of each setting's wall time to ``random``'s, measured in the same run. The numbers
behind docs/decisions.md, "CMA-ES may start at the best evaluated or quasi-random point".

Run: ``.venv/bin/python benchmarks/bench_cma_start.py [cartpole|mountain-car ...]`` (or
``make bench``; 14.5 min at load 3, one process; not timed on idle cores).
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np
import torch

from _figure_cell import check_scenarios, figure_cell

#: scenario: (the figure whose settings it runs, the algorithm, run, episodes logged)
SCENARIOS: dict[str, tuple[str, str, int, int]] = {
    "cartpole": ("fig5.6", "mboa", 1, 30),
    "mountain-car": ("fig5.4", "mboa-hand", 0, 16),
}


def mboa_log(
    scenario: str, cma_start: str
) -> tuple[list[tuple[float, float]], list[float], float, float]:
    """(chosen log EI, best log EI at the evaluated policies) per iteration, every return
    obtained, the wall time and the figure's solved return, for the first episodes of
    ``scenario`` under ``cma_start``."""
    from bayesrl.experiments.runner import one_blas_thread
    from bayesrl.policies import bo

    figure, algorithm, run, episodes = SCENARIOS[scenario]
    config, learner, settings, problem, learn_rng = figure_cell(
        figure, algorithm, run, {"bo.acq.cma_start": cma_start}
    )
    scores: list[tuple[float, float]] = []
    real = bo.maximize_acquisition

    def logged(acq: Any, dim: int, acq_settings: Any, rng: Any, **kwargs: Any) -> Any:
        theta, value = real(acq, dim, acq_settings, rng, **kwargs)
        with torch.no_grad():
            evaluated = acq(acq.model.train_inputs[0][:, None, :]).max()
        scores.append((float(value), float(evaluated)))
        return theta, value

    bo.maximize_acquisition = logged
    start = time.perf_counter()
    try:
        with one_blas_thread():
            for checkpoint in learner(problem, settings, learn_rng):
                if checkpoint.episodes >= episodes:
                    break
    finally:
        bo.maximize_acquisition = real
    returns = list(problem.core.returns[:episodes])  # the ExperienceRecorder's episodes
    return scores, returns, time.perf_counter() - start, config.solved_return


def main(scenarios: list[str]) -> None:
    check_scenarios(scenarios, SCENARIOS)
    torch.set_num_threads(1)
    for scenario in scenarios:
        walls = {}
        for cma_start in ("random", "best", "both"):
            scores, returns, wall, solved_return = mboa_log(scenario, cma_start)
            below = sum(chosen < evaluated - 1e-9 for chosen, evaluated in scores)
            solved = np.asarray(returns) >= solved_return
            tail = next((i + 1 for i in range(len(solved)) if solved[i:].all()), None)
            walls[cma_start] = wall
            print(
                f"{scenario}  cma_start={cma_start:6s}  choice below the best evaluated "
                f"policy: {below}/{len(scores)} iterations (chosen log EI "
                f"{min(c for c, _ in scores):.1f} to {max(c for c, _ in scores):.1f})  "
                f"returns >= {solved_return:g}: {int(solved.sum())}/{len(returns)}  mean "
                f"return {np.mean(returns):.0f}  all solved from episode {tail}  "
                f"wall {wall:.0f} s  load {os.getloadavg()[0]:.2f}",
                flush=True,
            )
        print(
            f"{scenario}  wall time over random's: best {walls['best'] / walls['random']:.2f}x,"
            f" both {walls['both'] / walls['random']:.2f}x"
        )


if __name__ == "__main__":
    main(sys.argv[1:] or list(SCENARIOS))
