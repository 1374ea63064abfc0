"""MBOA on cart-pole: where CMA-ES starts (``bo.acq.cma_start``), random against best.

MBOA's acquisition is maximised by CMA-ES (its model-based mean has no gradient). Under the
default ``cma_start="random"`` CMA-ES starts at a uniform point of [−0.5, 0.5]^d; far from
the data log EI is a plateau, and on the cart-pole the search stays on it. This script
runs MBOA for EPISODES episodes of fig5.6's cart-pole (its config, seed 0, run RUN) under
each setting, and logs at every BO iteration:

- the log EI of the policy CMA-ES chose, and the best log EI among the policies evaluated
  so far (their model-based means are cached, so scoring them is free);
- the return the chosen policy then obtained.

It prints, per setting: the iterations whose choice scored below the best evaluated
policy, the returns that reached fig5.6's solved return (1000), the mean return, the first
episode from which every return reached it, and the wall time with the load average. The
last line is the ratio of the two settings' mean returns (best over random). The numbers
behind docs/decisions.md, "CMA-ES may start at the best evaluated or quasi-random point".

Run: ``.venv/bin/python benchmarks/bench_cma_start.py`` (or ``make bench``; ~5 min on two
idle cores).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any

import numpy as np
import torch

EPISODES = 30
RUN = 1
SETTINGS = {"env": "cartpole", "episodes": 1500, "eval_every": 10, "value": "online"}


def mboa_log(cma_start: str) -> tuple[list[tuple[float, float]], list[float], float]:
    """(chosen log EI, best log EI at the evaluated policies) per iteration, every return
    obtained, and the wall time, for one MBOA run under ``cma_start``."""
    from bayesrl.experiments import policy_search
    from bayesrl.experiments.base import apply_settings
    from bayesrl.experiments.runner import cell_rng, one_blas_thread
    from bayesrl.policies import bo

    config = apply_settings(policy_search.PolicySearchConfig(), SETTINGS)
    acq_settings = dataclasses.replace(config.bo.acq, cma_start=cma_start)
    settings = dataclasses.replace(config.bo, acq=acq_settings)
    learn_rng, _ = cell_rng(0, RUN).spawn(2)  # as run_cell draws it
    problem = policy_search.make_problem(config)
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
            for checkpoint in bo.mboa(problem, settings, learn_rng):
                if checkpoint.episodes >= EPISODES:
                    break
    finally:
        bo.maximize_acquisition = real
    returns = list(problem.core.returns[:EPISODES])  # the ExperienceRecorder's episodes
    return scores, returns, time.perf_counter() - start


def main() -> None:
    torch.set_num_threads(1)
    means = {}
    for cma_start in ("random", "best"):
        scores, returns, wall = mboa_log(cma_start)
        below = sum(chosen < evaluated - 1e-9 for chosen, evaluated in scores)
        solved = np.asarray(returns) >= 1000.0
        tail = next((i + 1 for i in range(len(solved)) if solved[i:].all()), None)
        means[cma_start] = float(np.mean(returns))
        print(
            f"cma_start={cma_start:6s}  choice below the best evaluated policy: "
            f"{below}/{len(scores)} iterations (chosen log EI {min(c for c, _ in scores):.1f} "
            f"to {max(c for c, _ in scores):.1f})  returns >= 1000: {int(solved.sum())}/"
            f"{len(returns)}  mean return {means[cma_start]:.0f}  all solved from episode "
            f"{tail}  wall {wall:.0f} s  load {os.getloadavg()[0]:.2f}"
        )
    print(f"mean return, best / random: {means['best'] / means['random']:.2f}x")


if __name__ == "__main__":
    main()
