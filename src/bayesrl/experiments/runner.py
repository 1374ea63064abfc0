"""Runs the (algorithm, run) cells of an experiment on a backend and stores each as it ends.

Seeding: run r of every algorithm draws from ``numpy.random.SeedSequence(seed).spawn(R)[r]``,
so algorithms are compared on common random numbers (the same start states and the same
evaluation noise where they consume randomness alike), and a cell's numbers depend only on
(seed, run, algorithm, config) — not on the backend, the number of workers, the order in
which cells finish, or which cells were already done.

Backends: ``local`` runs cells in this process (``workers=1``) or in a pool of spawned
processes; ``ray`` submits them as Ray tasks to a local Ray (started here) or to the cluster
at ``address``. Cells are written by this process as they complete, so a killed run loses
only the cells in flight.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from bayesrl.errors import ConfigError
from bayesrl.experiments.base import CellResult, Experiment, config_from_dict, config_to_dict
from bayesrl.experiments.store import ResultsStore
from bayesrl.utils import check_positive_int

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Cell:
    """One unit of work: an algorithm's run r."""

    algorithm: str
    run: int


def cell_rng(seed: int, run: int) -> np.random.Generator:
    """The generator of run ``run``: child ``run`` of ``SeedSequence(seed)``."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(run + 1)[run])


def execute_cell(
    experiment_name: str,
    config_data: dict[str, Any],
    algorithm: str,
    run: int,
    seed: int,
    progress: bool,
) -> tuple[CellResult, float]:
    """Run one cell from plain data (picklable: used by every backend)."""
    import torch

    from bayesrl.experiments.registry import get_experiment

    # One torch thread in every cell, whatever runs it: Ray workers start with one thread,
    # local processes with one per core, and reductions split across threads round
    # differently. Cells are the unit of parallelism anyway. The caller's setting is restored.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        experiment = get_experiment(experiment_name)
        config = config_from_dict(experiment.config_cls, config_data)
        start = time.perf_counter()
        result = experiment.run_cell(config, algorithm, cell_rng(seed, run), progress=progress)
        return result, time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)


@dataclass
class RunReport:
    """What :func:`run_experiment` did."""

    out: Path
    ran: int
    skipped: int
    summary: dict[str, Any]


def run_experiment(
    experiment: Experiment,
    config: Any,
    algorithms: Sequence[str],
    runs: int,
    seed: int,
    out: Path | str,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    quiet: bool = False,
    log: Callable[[str], None] = print,
) -> RunReport:
    """Run the missing cells of ``algorithms`` × ``range(runs)`` and rebuild the outputs.

    Raises:
        ConfigError: bad algorithms, runs, workers or backend, or an ``out`` that holds
            results of another config — before anything is written.
    """
    experiment.check_algorithms(algorithms)
    check_positive_int("--runs", runs, ConfigError)
    check_positive_int("--workers", workers, ConfigError)
    if backend not in BACKENDS:
        raise ConfigError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    store = ResultsStore(out)
    manifest = {"experiment": experiment.name, "seed": seed, "config": config_to_dict(config)}
    store.check_compatible(manifest)
    store.write_manifest(manifest)

    todo = [Cell(a, r) for a in algorithms for r in range(runs)]
    pending = [c for c in todo if not store.has_cell(c.algorithm, c.run)]
    skipped = len(todo) - len(pending)
    if skipped:
        log(f"skipping {skipped} finished cell{'s' if skipped != 1 else ''} found in {store.root}")
    bar = tqdm(total=len(pending), desc=experiment.name, unit="cell", disable=quiet)
    inner_progress = not quiet and workers == 1 and backend == "local"
    args = {"config_data": config_to_dict(config), "seed": seed, "progress": inner_progress}
    for cell, (result, wall) in _backend(backend, workers, address)(experiment.name, pending, args):
        store.write_cell(cell.algorithm, cell.run, result, wall)
        bar.update(1)
    bar.close()
    summary = rebuild_outputs(experiment, config, store)
    return RunReport(store.root, len(pending), skipped, summary)


def rebuild_outputs(experiment: Experiment, config: Any, store: ResultsStore) -> dict[str, Any]:
    """curves.csv, summary.json and curves.png from all cells in the store."""
    from bayesrl.reports.figures import plot_learning_curves

    cells = store.cells()
    store.write_curves_csv(experiment.name, cells)
    headline: dict[str, Any] = {}
    if experiment.headline is not None and cells:
        by_alg: dict[str, list[CellResult]] = {}
        for c in cells:
            by_alg.setdefault(c.algorithm, []).append(CellResult(rows=c.rows, metrics=c.metrics))
        headline = experiment.headline(config, by_alg)
    summary = store.write_summary(experiment, config, cells, headline)
    plot_learning_curves(summary, store.root / "curves.png")
    return summary


Executor = Callable[
    [str, Sequence[Cell], dict[str, Any]], Iterator[tuple[Cell, tuple[CellResult, float]]]
]


def _backend(name: str, workers: int, address: str | None) -> Executor:
    if name == "ray":
        return lambda exp, cells, args: _run_ray(exp, cells, args, workers, address)
    if workers == 1:
        return _run_sequential
    return lambda exp, cells, args: _run_pool(exp, cells, args, workers)


def _run_sequential(
    experiment: str, cells: Sequence[Cell], args: dict[str, Any]
) -> Iterator[tuple[Cell, tuple[CellResult, float]]]:
    for cell in cells:
        yield cell, execute_cell(experiment, algorithm=cell.algorithm, run=cell.run, **args)


def _die_with_parent() -> None:
    """Pool-worker initializer: on Linux, ask to be killed when the parent process dies.

    A parent killed by a signal runs no clean-up, and its spawned workers would otherwise
    compute their cells to the end, orphaned, results lost (PR_SET_PDEATHSIG, prctl(2)).
    """
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        pr_set_pdeathsig = 1
        ctypes.CDLL(None).prctl(pr_set_pdeathsig, signal.SIGKILL)


def _run_pool(
    experiment: str, cells: Sequence[Cell], args: dict[str, Any], workers: int
) -> Iterator[tuple[Cell, tuple[CellResult, float]]]:
    if not cells:
        return
    # Spawned, not forked: torch and PyTensor hold threads and locks a fork would copy.
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=get_context("spawn"), initializer=_die_with_parent
    ) as pool:
        futures = {
            pool.submit(execute_cell, experiment, algorithm=c.algorithm, run=c.run, **args): c
            for c in cells
        }
        while futures:
            done, _ = wait(futures, return_when=FIRST_COMPLETED)
            for future in done:
                yield futures.pop(future), future.result()


def _run_ray(
    experiment: str, cells: Sequence[Cell], args: dict[str, Any], workers: int, address: str | None
) -> Iterator[tuple[Cell, tuple[CellResult, float]]]:
    try:
        import ray
    except ImportError as err:  # pragma: no cover - ray is in the 'distributed' extra
        raise ConfigError("--backend ray needs Ray: pip install 'bayesrl[distributed]'") from err
    if not cells:
        return
    started_here = not ray.is_initialized()
    if started_here:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(execute_cell)
        refs = {
            remote.remote(experiment, algorithm=c.algorithm, run=c.run, **args): c  # type: ignore[call-arg]
            for c in cells
        }
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                yield refs.pop(ref), ray.get(ref)
    finally:
        if started_here:
            ray.shutdown()
