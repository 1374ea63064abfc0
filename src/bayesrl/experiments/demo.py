"""``bayesrl demo``: a small run of every experiment family, each with its table and report.

One run per family of the thesis, at settings small enough that the whole demo takes a few
minutes on two cores (the wall times are in docs/decisions.md):

- ``mtrl`` (ch. 3): the hierarchical agent against the uninformed and pooled ones on small
  coloured mazes;
- ``roles`` (ch. 4): BPS with the role prior against OLPOMDP and random play on map 1;
- ``policy-search`` (ch. 5): BOA and MBOA against random search and CMA-ES on cart-pole;
- ``preference`` (ch. 6): QBD against random queries on mountain car.

Each run's results directory holds ``summary.json``, ``curves.csv``, the plots and a
``report.html``; the demo ends by printing the path of every report. A second demo in the
same ``--out`` reuses the finished cells, as ``bayesrl run`` does.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bayesrl.experiments.cli import _print_report, _run, controller_table


@dataclass(frozen=True)
class DemoRun:
    """One experiment of the demo: what it shows and at which settings."""

    experiment: str
    """The experiment (``bayesrl list``)."""
    algorithms: tuple[str, ...]
    """The algorithms compared."""
    settings: Mapping[str, Any] = field(default_factory=dict)
    """Overrides of the experiment's defaults (``--set`` keys)."""
    runs: int = 1
    """Runs per algorithm."""
    title: str = ""
    """One line saying what the run shows."""

    @property
    def directory(self) -> str:
        """The run's results directory under the demo's ``--out``."""
        return self.experiment


#: The demo's runs, one per experiment family, in the thesis's chapter order.
DEMO_RUNS: tuple[DemoRun, ...] = (
    DemoRun(
        "mtrl",
        ("hb-mtrl", "uninformed", "pooled"),
        {
            "size": 8,
            "n_colors": 3,
            "n_classes": 2,
            "train_tasks": 4,
            "test_tasks": 4,
            "episodes": 3,
            "draws": 60,
            "tune": 60,
            "truncation": 5,
        },
        1,
        "ch. 3: transfer through a DP mixture over MDP classes (coloured mazes)",
    ),
    DemoRun(
        "roles",
        ("bps", "olpomdp", "random"),
        {
            "map": 1,
            "episodes": 10,
            "episodes_per_iteration": 10,
            "expert_episodes": 10,
            "mcmc_draws": 20,
            "tune": 20,
            "max_treedepth": 3,
            "eval_episodes": 5,
            "final_eval_episodes": 10,
        },
        1,
        "ch. 4: Bayesian policy search with a DP prior over roles (tactical battle, map 1)",
    ),
    DemoRun(
        "policy-search",
        ("boa-se", "mboa", "random-search", "cma-es"),
        {"env": "cartpole", "episodes": 10, "eval_every": 5, "eval_episodes": 4},
        1,
        "ch. 5: Bayesian optimisation of the policy's return (cart-pole)",
    ),
    DemoRun(
        "preference",
        ("qbd", "random"),
        {
            "env": "mountain-car",
            "n_queries": 6,
            "eval_every": 3,
            "eval_episodes": 4,
            "posterior_draws": 60,
            "tune": 60,
            "baseline_policies": 8,
        },
        1,
        "ch. 6: active learning from trajectory preference queries (mountain car)",
    ),
)


def run_demo(args: argparse.Namespace, runs: tuple[DemoRun, ...] | None = None) -> list[Path]:
    """Run every demo run (``runs``, default :data:`DEMO_RUNS`) into ``args.out``.

    Prints each run's table, its wall time and, at the end, the path of every
    ``report.html``; returns those paths.
    """
    from bayesrl.reports.html import write_report

    start, cpu = time.perf_counter(), time.process_time()
    out = Path(args.out)
    reports: list[Path] = []
    times: list[tuple[str, float, float]] = []
    print("Reference controllers and random policies of the thesis's policy classes:")
    print(controller_table(16, args.seed))
    times.append(("controllers", time.perf_counter() - start, time.process_time() - cpu))
    for run in DEMO_RUNS if runs is None else runs:
        t0, c0 = time.perf_counter(), time.process_time()
        print(f"\n== {run.title or run.experiment}")
        print(f"{run.experiment} {dict(run.settings)} x {run.runs} run(s):")
        report = _run(
            run.experiment,
            list(run.algorithms),
            run.runs,
            args.seed,
            dict(run.settings),
            out / run.directory,
            args,
        )
        _print_report(report)
        reports.append(write_report(out / run.directory))
        times.append((run.experiment, time.perf_counter() - t0, time.process_time() - c0))
    # CPU time of this process too: on a shared machine the wall time says little.
    print("\nwall (CPU) time: " + ", ".join(f"{n} {w:.0f} s ({c:.0f} s)" for n, w, c in times))
    print(
        f"demo wall time: {time.perf_counter() - start:.0f} s "
        f"(CPU {time.process_time() - cpu:.0f} s); reports:"
    )
    for path in reports:
        print(f"  {path}")
    return reports
