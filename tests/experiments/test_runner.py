"""Cells, seeds, resume, backends: identical numbers whatever runs them."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bayesrl.experiments.base import apply_settings
from bayesrl.experiments.registry import get_experiment
from bayesrl.experiments.runner import cell_rng, run_experiment
from bayesrl.reports.statistics import iqm, stratified_bootstrap_interval

FAST = {"env": "cartpole", "episodes": 24, "eval_every": 8, "eval_episodes": 3}
#: BO cells at a small budget: a short horizon and a small L-BFGS-B budget.
BO_FAST = {
    **FAST,
    "episodes": 6,
    "eval_every": 2,
    "horizon": 100,
    "bo.acq.raw_samples": 32,
    "bo.acq.restarts": 2,
    "bo.acq.lbfgs_maxiter": 30,
}


def _run(out: Path, settings: dict | None = None, **kwargs) -> dict:
    experiment = get_experiment("policy-search")
    config = apply_settings(experiment.default_config(), settings or FAST)
    options = {"algorithms": ["random-search", "cma-es"], "runs": 2, "seed": 7, "quiet": True}
    options.update({"log": lambda _: None, **kwargs})
    return run_experiment(experiment, config, out=out, **options).summary


def test_outputs_and_their_shape(tmp_path: Path) -> None:
    summary = _run(tmp_path)
    lines = (tmp_path / "curves.csv").read_text().splitlines()
    assert lines[0] == "experiment,algorithm,run,x,value"
    assert len(lines) == 1 + 2 * 2 * 3  # algorithms x runs x curve points
    assert {line.split(",")[3] for line in lines[1:]} == {"8.0", "16.0", "24.0"}
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    assert len(list((tmp_path / "cells").glob("*.json"))) == 4
    curve = summary["algorithms"]["cma-es"]["curve"]
    assert [p["x"] for p in curve] == [8.0, 16.0, 24.0]
    rows = [line.split(",") for line in lines[1:]]
    values = [float(r[4]) for r in rows if r[1] == "cma-es" and r[3] == "24.0"]
    assert len(values) == 2
    assert curve[-1]["mean"] == pytest.approx(np.mean(values))
    assert curve[-1]["iqm"] == pytest.approx(iqm(values))
    low, high = stratified_bootstrap_interval(values)
    assert (curve[-1]["ci95_low"], curve[-1]["ci95_high"]) == pytest.approx((low, high))
    assert min(values) <= low <= high <= max(values)
    assert "stratified-bootstrap" in summary["algorithms"]["cma-es"]["interval"]
    assert set(summary["wall_time_per_cell"]) == {
        "random-search/run0",
        "random-search/run1",
        "cma-es/run0",
        "cma-es/run1",
    }
    assert summary["versions"]["numpy"] == np.__version__
    assert "incumbent" in summary["value_definition"]
    assert summary["headline"]["threshold"] == 1000.0


def test_cell_seeds_come_from_seed_sequence_spawn() -> None:
    expected = np.random.default_rng(np.random.SeedSequence(3).spawn(5)[4]).random()
    assert cell_rng(3, 4).random() == expected
    assert cell_rng(3, 1).random() != cell_rng(3, 2).random()


def test_resume_skips_finished_cells_and_changes_nothing(tmp_path: Path) -> None:
    _run(tmp_path, runs=1)
    first_cell = (tmp_path / "cells" / "cma-es__run000.json").read_text()
    messages: list[str] = []
    experiment = get_experiment("policy-search")
    config = apply_settings(experiment.default_config(), FAST)
    report = run_experiment(
        experiment,
        config,
        ["random-search", "cma-es"],
        runs=2,
        seed=7,
        out=tmp_path,
        quiet=True,
        log=messages.append,
    )
    assert report.skipped == 2 and report.ran == 2
    assert messages == [f"skipping 2 finished cells found in {tmp_path}"]
    assert (tmp_path / "cells" / "cma-es__run000.json").read_text() == first_cell
    fresh = tmp_path.parent / "fresh"
    _run(fresh)
    assert (fresh / "curves.csv").read_text() == (tmp_path / "curves.csv").read_text()


#: BO cells too: the pool and Ray run each cell in a fresh process, whose torch generator
#: starts in another state, so the GP fits must not draw from it (see test_determinism.py).
WITH_BO: dict[str, Any] = {
    "algorithms": ["random-search", "cma-es", "boa-bbk", "mboa"],
    "runs": 1,
    "settings": BO_FAST,
}


def test_local_one_and_two_workers_are_bit_identical(tmp_path: Path) -> None:
    _run(tmp_path / "one", workers=1, **WITH_BO)
    assert len((tmp_path / "one" / "curves.csv").read_text().splitlines()) == 1 + 4 * 3
    _run(tmp_path / "two", workers=2, **WITH_BO)
    assert (tmp_path / "one" / "curves.csv").read_text() == (
        tmp_path / "two" / "curves.csv"
    ).read_text()


def test_ray_backend_is_bit_identical_to_local(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    _run(tmp_path / "local", **WITH_BO)
    messages: list[str] = []
    _run(tmp_path / "ray", backend="ray", workers=2, log=messages.append, **WITH_BO)
    assert "local Ray on 127.0.0.1 (dashboard off)" in messages  # on this machine only
    assert (tmp_path / "local" / "curves.csv").read_text() == (
        tmp_path / "ray" / "curves.csv"
    ).read_text()


def test_sigkill_loses_only_cells_in_flight(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    args = [
        str(Path(sys.executable).parent / "bayesrl"), "run", "policy-search",
        "--algorithms", "cma-es", "--runs", "5", "--seed", "1", "--quiet", "--out", str(out),
        "--set", "env=cartpole", "--set", "episodes=100", "--set", "eval_every=50",
    ]  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while (
        time.time() < deadline
        and len(list((out / "cells").glob("*.json")) if (out / "cells").exists() else []) < 2
    ):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    survivors = sorted((out / "cells").glob("*.json"))
    assert 2 <= len(survivors) < 5, "the run should be killed part-way"
    for path in survivors:
        assert json.loads(path.read_text())["algorithm"] == "cma-es"  # whole files only
    resumed = subprocess.run(args, capture_output=True, text=True, check=True)
    assert f"skipping {len(survivors)} finished cell" in resumed.stdout + resumed.stderr
    reference = tmp_path / "reference"
    ref_args = [a if a != str(out) else str(reference) for a in args]
    subprocess.run(ref_args, check=True, capture_output=True)
    assert (out / "curves.csv").read_text() == (reference / "curves.csv").read_text()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_pool_workers_die_with_a_killed_parent(tmp_path: Path) -> None:
    out = tmp_path / "orphans"
    args = [
        str(Path(sys.executable).parent / "bayesrl"), "run", "policy-search",
        "--algorithms", "cma-es", "--runs", "40", "--workers", "2", "--quiet", "--out", str(out),
        "--set", "env=cartpole", "--set", "episodes=100", "--set", "eval_every=50",
    ]  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: list[int] = []
    deadline = time.time() + 240  # the CLI imports everything first: slow on a busy machine
    while time.time() < deadline and len(children) < 2:
        ps = subprocess.run(
            ["ps", "-o", "pid=", "--ppid", str(proc.pid)], capture_output=True, text=True
        )
        children = [int(p) for p in ps.stdout.split()]
        time.sleep(0.2)
    assert children, "the pool should have started workers"
    # A finished cell means the workers ran their initializer and are taking tasks.
    while time.time() < deadline + 120 and not list(out.glob("cells/*.json")):
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    alive = children
    while time.time() < deadline and alive:
        alive = [
            p
            for p in children
            if Path(f"/proc/{p}").exists()
            and "Z" not in Path(f"/proc/{p}/stat").read_text().split()[2]
        ]
        time.sleep(0.2)
    assert alive == []


def test_cells_run_run_major(tmp_path: Path) -> None:
    # Every algorithm's run 0 before any run 1: stopped part-way, a figure has about as
    # many runs of each algorithm. The finished cells' files are written in that order.
    out = tmp_path / "order"
    _run(out, workers=1, runs=2)
    cells = sorted((out / "cells").glob("*.json"), key=lambda p: p.stat().st_mtime_ns)
    order = [(c["run"], c["algorithm"]) for c in map(lambda p: json.loads(p.read_text()), cells)]
    assert order == [(0, "random-search"), (0, "cma-es"), (1, "random-search"), (1, "cma-es")]


def test_a_cell_runs_with_one_blas_thread_and_gives_the_callers_back(monkeypatch: Any) -> None:
    # Two workers on two cores with a BLAS thread per core ran four busy threads (OpenBLAS
    # spins between calls): a cell runs with one BLAS thread, as with one torch thread.
    from threadpoolctl import threadpool_info, threadpool_limits

    from bayesrl.experiments import registry, runner

    def blas_threads() -> list[int]:
        return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]

    experiment = get_experiment("policy-search")
    seen: list[list[int]] = []

    def run_cell(config: Any, algorithm: str, rng: Any, **kwargs: Any) -> Any:
        seen.append(blas_threads())
        raise RuntimeError("cell body ran")

    patched = dataclasses.replace(experiment, run_cell=run_cell)
    monkeypatch.setattr(registry, "get_experiment", lambda name: patched)
    config = apply_settings(experiment.default_config(), FAST)
    with threadpool_limits(limits=2, user_api="blas"):
        before = blas_threads()
        with pytest.raises(RuntimeError, match="cell body ran"):
            runner.execute_cell(
                "policy-search", runner.config_to_dict(config), "random-search", 0, 7, False
            )
        after = blas_threads()
    assert before and set(before) == {2}  # NumPy's OpenBLAS at least, at two threads
    assert seen == [[1] * len(before)]
    assert after == before


def test_a_blas_loaded_inside_a_cell_starts_at_one_thread() -> None:
    # threadpoolctl limits only the libraries already loaded: PyTensor's BLAS (the system's
    # OpenBLAS, loaded when its first graph compiles in the cell) starts at one thread through
    # the environment, and has the caller's count after. A fresh process: nothing compiled.
    script = """
import json, os
import numpy as np
from threadpoolctl import threadpool_info
from bayesrl.experiments.runner import one_blas_thread

def blas():
    return {d["filepath"]: d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"}

before = blas()
with one_blas_thread():
    import pytensor
    import pytensor.tensor as pt
    x = pt.matrix("x")
    pytensor.function([x], pt.dot(x, x))(np.ones((64, 64)))
    inside, variable = blas(), os.environ.get("OPENBLAS_NUM_THREADS")
print(json.dumps({"before": before, "inside": inside, "after": blas(), "variable": variable,
                  "variable_after": os.environ.get("OPENBLAS_NUM_THREADS")}))
"""
    env = {
        k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    }
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, env=env
    )
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    loaded = set(seen["inside"]) - set(seen["before"])
    assert loaded, f"no BLAS loaded inside the body: {seen}"  # PyTensor's, on this machine
    assert {seen["inside"][lib] for lib in seen["inside"]} == {1}
    caller = max(seen["before"].values())
    assert caller == (os.cpu_count() or 1) and {seen["after"][lib] for lib in loaded} == {caller}
    assert seen["after"] == {**seen["before"], **{lib: caller for lib in loaded}}
    assert (seen["variable"], seen["variable_after"]) == ("1", None)
