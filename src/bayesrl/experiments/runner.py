"""Runs the (algorithm, run) cells of an experiment on a backend and stores each as it ends.

Seeding: run r of every algorithm draws from ``numpy.random.SeedSequence(seed).spawn(R)[r]``,
so algorithms are compared on common random numbers (the same start states and the same
evaluation noise where they consume randomness alike), and a cell's numbers depend only on
(seed, run, algorithm, config) — not on the backend, the number of workers, the order in
which cells finish, or which cells were already done.

Backends: ``local`` runs cells in this process (``workers=1``) or in a pool of spawned
processes; ``ray`` submits them as Ray tasks to a local Ray (started here, bound to
127.0.0.1, no dashboard) or to the cluster at ``address``. Cells are written by this process
as they complete, so a killed run loses only the cells in flight (a resumable experiment's
cells only their progress since their last save in ``OUT/partial/``), and a cell that
raises loses only itself: the others go on, and the run ends with
:class:`~bayesrl.errors.CellsFailed` naming the failed cells (tracebacks in
``OUT/failures.log``).

Everything is checked before anything is written: the algorithms (known, and applicable to
the config), runs, workers, backend, seed, the ``--out`` directory (ours or empty, writable,
not another config's, not locked by another run) and the memory estimate of each
algorithm's big allocations against the memory budget.
"""

from __future__ import annotations

import os
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController, threadpool_limits
from tqdm.auto import tqdm

from bayesrl.errors import CellsFailed, ConfigError, MemoryBudgetError
from bayesrl.experiments.base import (
    CellResult,
    CellState,
    Experiment,
    config_from_dict,
    config_to_dict,
)
from bayesrl.experiments.store import ResultsStore, StoredCell, code_version, partial_path
from bayesrl.utils import (
    atomic_write,
    check_integer,
    check_memory,
    check_positive_int,
    memory_budget,
    use_memory_budget,
)

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Cell:
    """One unit of work: an algorithm's run r."""

    algorithm: str
    run: int


def cell_rng(seed: int, run: int) -> np.random.Generator:
    """The generator of run ``run``: child ``run`` of ``SeedSequence(seed)``."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(run + 1)[run])


#: Read by OpenBLAS and MKL when they load: a BLAS that a cell loads (PyTensor's, linked to
#: the system's OpenBLAS when its first graph compiles) starts with one thread.
_BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the body with one BLAS thread, in the BLAS libraries loaded before it and in those
    it loads; give the caller back its thread counts after.

    Cells are the unit of parallelism (one torch thread each, :func:`execute_cell`). With a
    BLAS thread per core, each of two workers' OpenBLAS kept a second thread busy (its
    threads spin between calls): an LSPI and a PPO cell side by side on two cores took 2.1x
    as long as at one BLAS thread, with the same curves (``benchmarks/bench_cell_threads.py``).
    :func:`threadpoolctl.threadpool_limits` sets the libraries already loaded; what it adds
    here: libraries loaded inside (whose thread count threadpoolctl cannot restore) start at
    one thread through the environment, and get afterwards the count the caller's BLAS had
    (``os.cpu_count()`` if none was loaded)."""
    before = {lib.filepath: lib.num_threads for lib in _blas_libraries()}
    saved = {name: os.environ.get(name) for name in _BLAS_THREAD_VARIABLES}
    os.environ.update(dict.fromkeys(_BLAS_THREAD_VARIABLES, "1"))
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        threads = max(before.values(), default=os.cpu_count() or 1)
        for lib in _blas_libraries():
            if lib.filepath not in before:
                lib.set_num_threads(threads)


def _blas_libraries() -> list[Any]:
    return [lib for lib in ThreadpoolController().lib_controllers if lib.user_api == "blas"]


def execute_cell(
    experiment_name: str,
    config_data: dict[str, Any],
    algorithm: str,
    run: int,
    seed: int,
    progress: bool,
    budget: int | None = None,
    partial: str | None = None,
    fingerprint: str | None = None,
    code: str | None = None,
) -> tuple[CellResult, float]:
    """Run one cell from plain data (picklable: used by every backend) under the memory
    budget ``budget`` (default :func:`~bayesrl.utils.memory_budget`).

    A resumable experiment's cell saves its progress under the directory ``partial`` (keyed
    by the results ``fingerprint``; see :class:`~bayesrl.experiments.base.CellState`) and
    goes on from a save found there; its wall time then includes the earlier sessions'.
    ``code`` is the run's :func:`~bayesrl.experiments.store.code_version` (default: this
    process's), recorded in the save, so a worker names the code its run began with."""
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
        with one_blas_thread():
            start = time.perf_counter()
            rng = cell_rng(seed, run)
            with use_memory_budget(budget):
                if not experiment.resumable:
                    result = experiment.run_cell(config, algorithm, rng, progress=progress)
                    return result, time.perf_counter() - start
                path = None if partial is None else partial_path(partial, algorithm, run)
                key = {"fingerprint": fingerprint, "algorithm": algorithm, "run": run, "seed": seed}
                state = CellState(path, key, code_version() if code is None else code)
                result = experiment.run_cell(config, algorithm, rng, progress=progress, state=state)
                if state.resumes:  # the cell's JSON says the code that ended it; this began it
                    result.metrics["code_started"] = state.first_code
                return result, state.seconds
    finally:
        torch.set_num_threads(threads)


#: What a backend yields per cell: its result and wall time, or the exception it raised
#: with its formatted traceback.
Outcome = tuple[CellResult, float] | tuple[BaseException, str]


def _failure(err: BaseException) -> tuple[BaseException, str]:
    return err, "".join(traceback.format_exception(err))


def check_memory_estimates(
    experiment: Experiment, config: Any, algorithms: Sequence[str], budget: int
) -> None:
    """Raise :class:`MemoryBudgetError` if an algorithm's estimated big allocations exceed
    ``budget`` bytes (nothing is allocated)."""
    if experiment.memory_estimate is None:
        return
    for algorithm in algorithms:
        parts, advice = experiment.memory_estimate(config, algorithm)
        if parts:
            check_memory(
                f"{algorithm} on {experiment.name} with these settings",
                parts,
                advice,
                MemoryBudgetError,
                budget,
            )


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
    memory: int | None = None,
) -> RunReport:
    """Run the missing cells of ``algorithms`` × ``range(runs)`` and rebuild the outputs.

    Args:
        memory: bytes each cell may allocate in its big arrays; default
            :func:`~bayesrl.utils.memory_budget`.

    Raises:
        ConfigError: bad algorithms (unknown or not applicable to ``config``), runs,
            workers, backend or seed, an ``out`` that is not usable or holds results of
            another config, a memory estimate over the budget — before anything is written;
            :class:`~bayesrl.errors.ResultsLocked` if another run holds ``out``.
        CellsFailed: some cells raised; every other cell was computed and stored, and the
            outputs rebuilt from them.
    """
    experiment.check_algorithms(algorithms, config)
    check_positive_int("--runs", runs, ConfigError)
    check_positive_int("--workers", workers, ConfigError)
    check_integer("--seed", seed, 0, ConfigError)
    if backend not in BACKENDS:
        raise ConfigError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    budget = memory_budget() if memory is None else check_positive_int("memory", memory)
    check_memory_estimates(experiment, config, algorithms, budget)
    store = ResultsStore(out)
    manifest = {"experiment": experiment.name, "seed": seed, "config": config_to_dict(config)}
    store.check_usable()
    store.check_compatible(manifest, added_keys=experiment.added_keys)
    with store.locked():
        # Again: another run may have begun meanwhile.
        store.check_compatible(manifest, added_keys=experiment.added_keys)
        store.write_manifest(manifest)
        print_ = store.fingerprint()
        done = {(c.algorithm, c.run) for c in store.cells(repair=True)}
        for algorithm, run in done:  # a run killed between storing a cell and this
            store.partial_path(algorithm, run).unlink(missing_ok=True)
        # Run-major: an interrupted run leaves every algorithm with about as many runs, so
        # a figure grown over several sessions compares like with like at each stop.
        todo = [Cell(a, r) for r in range(runs) for a in algorithms]
        pending = [c for c in todo if (c.algorithm, c.run) not in done]
        skipped = len(todo) - len(pending)
        if skipped:
            log(
                f"skipping {skipped} finished cell{'s' if skipped != 1 else ''} "
                f"found in {store.root}"
            )
        begun = store.begun_cells() if experiment.resumable and address is None else []
        saved = [(c.algorithm, c.run) for c in pending if (c.algorithm, c.run) in begun]
        if saved:
            names = ", ".join(f"{algorithm} run {run}" for algorithm, run in saved)
            log(f"resuming from their saves in {store.partial_dir}: {names}")
        bar = tqdm(total=len(pending), desc=experiment.name, unit="cell", disable=quiet)
        inner_progress = not quiet and workers == 1 and backend == "local"
        args = {
            "config_data": config_to_dict(config),
            "seed": seed,
            "progress": inner_progress,
            "budget": budget,
            # A cluster's workers may not see this filesystem: there, cells run whole.
            "partial": str(store.partial_dir) if address is None else None,
            "fingerprint": print_,
            # Read now: the code this run began with, not the tree at its first cell's end.
            "code": code_version(),
        }
        failures: list[tuple[Cell, BaseException, str]] = []
        executor = _backend(backend, workers, address, log)
        for cell, outcome in executor(experiment.name, pending, args):
            first, second = outcome
            if isinstance(first, BaseException):
                failures.append((cell, first, str(second)))
                log(f"cell {cell.algorithm} run {cell.run} failed: {_one_line(first)}")
            else:
                assert isinstance(second, float)
                store.write_cell(cell.algorithm, cell.run, first, second, print_)
                store.partial_path(cell.algorithm, cell.run).unlink(missing_ok=True)
            bar.update(1)
        bar.close()
        summary = rebuild_outputs(experiment, config, store)
        if failures:
            log_path = store.root / "failures.log"
            atomic_write(
                log_path,
                "\n".join(f"== {c.algorithm} run {c.run}\n{tb}" for c, _, tb in failures).encode(),
            )
            failures.sort(key=lambda f: todo.index(f[0]))
            raise CellsFailed(
                [(f"{c.algorithm} run {c.run}", _one_line(err)) for c, err, _ in failures],
                str(log_path),
            )
    return RunReport(store.root, len(pending), skipped, summary)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def rebuild_outputs(
    experiment: Experiment,
    config: Any,
    store: ResultsStore,
    cells: Sequence[StoredCell] | None = None,
) -> dict[str, Any]:
    """curves.csv, summary.json and curves.png from the counted cells of the store (or
    ``cells``, as :meth:`ResultsStore.cells` returned them)."""
    from bayesrl.reports.figures import plot_learning_curves

    cells = store.cells() if cells is None else cells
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


Executor = Callable[[str, Sequence[Cell], dict[str, Any]], Iterator[tuple[Cell, Outcome]]]


def _backend(
    name: str, workers: int, address: str | None, log: Callable[[str], None] = print
) -> Executor:
    if name == "ray":
        return lambda exp, cells, args: _run_ray(exp, cells, args, workers, address, log)
    if workers == 1:
        return _run_sequential
    return lambda exp, cells, args: _run_pool(exp, cells, args, workers)


def _run_sequential(
    experiment: str, cells: Sequence[Cell], args: dict[str, Any]
) -> Iterator[tuple[Cell, Outcome]]:
    for cell in cells:
        try:
            outcome: Outcome = execute_cell(
                experiment, algorithm=cell.algorithm, run=cell.run, **args
            )
        except Exception as err:
            outcome = _failure(err)
        yield cell, outcome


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
) -> Iterator[tuple[Cell, Outcome]]:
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
                cell = futures.pop(future)
                try:
                    outcome: Outcome = future.result()
                except Exception as err:  # the cell's own error, or a dead worker's
                    outcome = _failure(err)
                yield cell, outcome


#: Keyword arguments of the local Ray this process starts: no dashboard, quiet workers.
LOCAL_RAY: dict[str, Any] = {
    "include_dashboard": False,
    "log_to_driver": False,
    "_node_ip_address": "127.0.0.1",
}
#: Ray's switch for a loopback-only node. Ray resolves a node IP of 127.0.0.1 to the
#: machine's network address, except where "clusters" are disabled (its default on macOS and
#: Windows, ray-project/ray#18730); then the GCS, raylet and workers all listen on 127.0.0.1.
RAY_LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


@contextmanager
def _loopback_ray() -> Iterator[None]:
    """Within the block, a Ray started by ``ray.init()`` binds 127.0.0.1 only."""
    from ray._private import ray_constants

    saved_env, saved_flag = os.environ.get(RAY_LOOPBACK_ENV), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[RAY_LOOPBACK_ENV] = "0"  # inherited by the GCS, raylet and workers
    ray_constants.ENABLE_RAY_CLUSTER = False  # read when the node address is resolved
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved_flag
        if saved_env is None:
            os.environ.pop(RAY_LOOPBACK_ENV, None)
        else:
            os.environ[RAY_LOOPBACK_ENV] = saved_env


def _run_ray(
    experiment: str,
    cells: Sequence[Cell],
    args: dict[str, Any],
    workers: int,
    address: str | None,
    log: Callable[[str], None] = print,
) -> Iterator[tuple[Cell, Outcome]]:
    try:
        import ray
    except ImportError as err:  # pragma: no cover - ray is in the 'distributed' extra
        raise ConfigError("--backend ray needs Ray: pip install 'bayesrl[distributed]'") from err
    if not cells:
        return
    started_here = not ray.is_initialized()
    with ExitStack() as stack:
        if started_here:
            if address is None:
                # On this machine only: by default Ray binds the machine's network address,
                # reachable from the network. Only --address reaches elsewhere.
                stack.enter_context(_loopback_ray())
                ray.init(num_cpus=workers, **LOCAL_RAY)
                stack.callback(ray.shutdown)
                nodes = sorted({n["NodeManagerAddress"] for n in ray.nodes()})
                log(f"local Ray on {', '.join(nodes)} (dashboard off)")
            else:
                ray.init(address=address, log_to_driver=False)
                stack.callback(ray.shutdown)
        yield from _ray_cells(ray, experiment, cells, args)


def _ray_cells(
    ray: Any, experiment: str, cells: Sequence[Cell], args: dict[str, Any]
) -> Iterator[tuple[Cell, Outcome]]:
    remote = ray.remote(num_cpus=1)(execute_cell)
    refs = {remote.remote(experiment, algorithm=c.algorithm, run=c.run, **args): c for c in cells}
    while refs:
        done, _ = ray.wait(list(refs), num_returns=1)
        for ref in done:
            cell = refs.pop(ref)
            try:
                outcome: Outcome = ray.get(ref)
            except Exception as err:  # RayTaskError wraps the cell's own error
                outcome = _failure(getattr(err, "cause", None) or err)
            yield cell, outcome
