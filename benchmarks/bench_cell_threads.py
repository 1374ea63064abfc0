"""Two cells side by side on two workers: one BLAS thread per cell against one per core.

``bayesrl reproduce --workers 2`` runs two cells at once. Before stop 35 a cell ran with one
torch thread but NumPy's and SciPy's OpenBLAS at one thread per core, so on two cores two
workers could keep three or four threads busy (OpenBLAS's threads spin between calls for a
while). :func:`bayesrl.experiments.runner.execute_cell` now runs each cell under
:func:`~bayesrl.experiments.runner.one_blas_thread`. This script times the pair of cells
that met in fig5.6 -- LSPI (many small least-squares solves) beside PPO (torch) on cart-pole,
at a reduced budget of EPISODES episodes -- in two spawned worker processes, as
``--workers 2`` does:

- "per core": each worker calls the experiment's ``run_cell`` with one torch thread and
  OpenBLAS at ``os.cpu_count()`` threads (the old cell);
- "one": each worker calls ``execute_cell`` (today's cell: one torch and one BLAS thread).

The two settings are timed in alternation, REPEATS times each, so other work on the machine
weighs on both alike; the load average is printed beside each pair. Columns: each cell's own
wall time and the pair's (the time until both ended). The last line is the median pair time
per core over the median pair time at one thread (a speed-up when > 1); the line before it,
the largest difference between the two settings' curves (the same seed: zero unless the
thread count changes the rounding of a BLAS reduction).

Run: ``.venv/bin/python benchmarks/bench_cell_threads.py`` (or ``make bench``).
"""

from __future__ import annotations

import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

EPISODES = 150
ALGORITHMS = ("lspi", "ppo")
REPEATS = 3
SETTINGS = {"env": "cartpole", "episodes": EPISODES, "eval_every": 50, "eval_episodes": 5}


def _cell(mode: str, algorithm: str) -> tuple[float, list[float]]:
    """One cell in this (spawned) process: its wall time and its curve's values."""
    import torch
    from threadpoolctl import threadpool_limits

    from bayesrl.experiments import runner
    from bayesrl.experiments.base import apply_settings, config_to_dict
    from bayesrl.experiments.registry import get_experiment

    experiment = get_experiment("policy-search")
    config = apply_settings(experiment.default_config(), SETTINGS)
    start = time.perf_counter()
    if mode == "one":
        result, _ = runner.execute_cell(
            "policy-search", config_to_dict(config), algorithm, 0, 0, False
        )
    else:
        torch.set_num_threads(1)
        with threadpool_limits(limits=os.cpu_count() or 1, user_api="blas"):
            result = experiment.run_cell(config, algorithm, runner.cell_rng(0, 0))
    return time.perf_counter() - start, [float(value) for _, value in result.rows]


def pair(pool: ProcessPoolExecutor, mode: str) -> tuple[float, dict[str, Any]]:
    start = time.perf_counter()
    futures = {a: pool.submit(_cell, mode, a) for a in ALGORITHMS}
    cells = {a: f.result() for a, f in futures.items()}
    return time.perf_counter() - start, cells


def main() -> None:
    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.2f} at the start")
    print(f"{'blas threads':<14}" + "".join(f"{a + ' s':>10}" for a in ALGORITHMS)
          + f"{'pair s':>10}{'load':>7}")  # fmt: skip
    times: dict[str, list[float]] = {"per core": [], "one": []}
    curves: dict[str, dict[str, list[float]]] = {}
    with ProcessPoolExecutor(max_workers=2, mp_context=get_context("spawn")) as pool:
        pair(pool, "one")  # warm-up: imports and first compilations in both workers
        for _ in range(REPEATS):
            for mode in ("per core", "one"):
                wall, cells = pair(pool, mode)
                times[mode].append(wall)
                for a, (_, curve) in cells.items():
                    curves.setdefault(a, {})[mode] = curve
                row = "".join(f"{cells[a][0]:>10.1f}" for a in ALGORITHMS)
                print(f"{mode:<14}{row}{wall:>10.1f}{os.getloadavg()[0]:>7.2f}")
    gap = max(
        abs(x - y) for c in curves.values() for x, y in zip(c["per core"], c["one"], strict=True)
    )
    print(f"largest difference between the settings' curves: {gap:.3g}")
    ratio = statistics.median(times["per core"]) / statistics.median(times["one"])
    print(f"bench_cell_threads: pair time, BLAS per core / one BLAS thread = {ratio:.2f}")


if __name__ == "__main__":
    main()
