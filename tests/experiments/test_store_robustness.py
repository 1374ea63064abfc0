"""The results store under hostile but realistic use (issue 14): concurrent runs, failing
cells, damaged or foreign files, non-finite settings, bad ``--out`` paths, permissions."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import stat
import time
from pathlib import Path
from typing import Any

import pytest

from bayesrl.errors import CellsFailed, ResultsWarning
from bayesrl.experiments.base import apply_settings
from bayesrl.experiments.cli import main
from bayesrl.experiments.registry import get_experiment
from bayesrl.experiments.runner import run_experiment
from bayesrl.experiments.store import ResultsStore

TINY = {"env": "cartpole", "episodes": 4, "eval_every": 2, "eval_episodes": 1, "horizon": 30}


def _argv(out: Path, runs: int = 2, **settings: Any) -> list[str]:
    merged = {**TINY, **settings}
    sets = [item for key, value in merged.items() for item in ("--set", f"{key}={value}")]
    return [
        "run", "policy-search", "--algorithms", "random-search", "--runs", str(runs),
        "--quiet", "--out", str(out), *sets,
    ]  # fmt: skip


def _cells(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))]


# -- concurrent runs ---------------------------------------------------------------------
def _run_at(start: float, argv: list[str]) -> tuple[int, str]:
    """Pool task: wait until ``start``, then run the CLI; its exit code and stderr."""
    import contextlib
    import io

    err = io.StringIO()
    while time.time() < start:
        time.sleep(0.001)
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    return code, err.getvalue()


def test_two_configs_started_at_once_into_one_out_never_corrupt_it(tmp_path: Path) -> None:
    """20 trials of two runs with different episodes started at the same instant into one
    --out: one of them runs, the other is refused with exit 2 (locked, or another config's
    directory), and every counted cell was computed under the manifest's config."""
    trials = 20
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.starmap(_run_at, [(0.0, ["list"])] * 2)  # import bayesrl in both workers first
        for trial in range(trials):
            out = tmp_path / f"t{trial}"
            start = time.time() + 0.1
            a = pool.apply_async(_run_at, (start, _argv(out, episodes=4)))
            b = pool.apply_async(_run_at, (start, _argv(out, episodes=6)))
            (code_a, err_a), (code_b, err_b) = a.get(120), b.get(120)
            assert sorted([code_a, code_b]) == [0, 2], (err_a, err_b)
            refusal = err_a if code_a == 2 else err_b
            assert refusal.count("\n") == 1
            assert "is in use by another run (pid" in refusal or "different config" in refusal
            manifest = json.loads((out / "manifest.json").read_text())
            episodes = manifest["config"]["episodes"]
            grid = [float(x) for x in range(2, episodes + 1, 2)]
            cells = _cells(out)
            assert len(cells) == 2
            for cell in cells:
                assert cell["fingerprint"] == manifest["fingerprint"]
                assert [x for x, _ in cell["rows"]] == grid
            summary = json.loads((out / "summary.json").read_text())
            assert summary["config"]["episodes"] == episodes
            assert summary["algorithms"]["random-search"]["runs"] == [0, 1]


def test_a_run_into_a_locked_out_exits_2_naming_the_holder(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    store = ResultsStore(out)
    with store.locked():
        assert main(_argv(out)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert f"is in use by another run (pid {os.getpid()} on" in err
    assert not (out / "manifest.json").exists()
    assert main(_argv(out)) == 0  # the lock is released with its holder


# -- failing cells -----------------------------------------------------------------------
def test_a_failing_cell_in_the_pool_keeps_the_finished_ones(tmp_path: Path) -> None:
    """lspi fails in its cells (observation ranges of the wrong length, found only once the
    cell builds its basis); the random-search cells after it are computed and kept."""
    experiment = get_experiment("policy-search")
    config = apply_settings(experiment.default_config(), TINY)
    bad = dataclasses.replace(
        config, lspi=dataclasses.replace(config.lspi, observation_ranges=((0.0, 1.0),))
    )
    with pytest.raises(CellsFailed) as caught:
        run_experiment(
            experiment,
            bad,
            ["lspi", "random-search"],
            runs=2,
            seed=0,
            out=tmp_path,
            workers=2,
            quiet=True,
            log=lambda _: None,
        )
    assert [label for label, _ in caught.value.failures] == ["lspi run 0", "lspi run 1"]
    assert "observation_ranges must have one (low, high) pair" in str(caught.value)
    assert "observation_ranges" in (tmp_path / "failures.log").read_text()
    assert sorted((c["algorithm"], c["run"]) for c in _cells(tmp_path)) == [
        ("random-search", 0),
        ("random-search", 1),
    ]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert list(summary["algorithms"]) == ["random-search"]


def test_cli_exits_1_naming_the_failed_cells(tmp_path: Path, capsys) -> None:
    argv = _argv(tmp_path, runs=1, **{"lspi.observation_ranges": "(0, 1),"})
    argv[argv.index("random-search")] = "random-search,lspi"
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("bayesrl: error: 1 cell failed (lspi run 0): first error: ")
    assert len(_cells(tmp_path)) == 1


# -- damaged, foreign, copied and mislabelled cells ---------------------------------------
def test_damaged_cells_are_named_set_aside_and_recomputed(tmp_path: Path, capsys) -> None:
    out, fresh = tmp_path / "r", tmp_path / "fresh"
    assert main(_argv(out, runs=4)) == 0
    assert main(_argv(fresh, runs=4)) == 0
    cells = out / "cells"
    whole = (cells / "random-search__run000.json").read_text()
    (cells / "random-search__run000.json").write_text(whole[: len(whole) // 2])  # truncated
    (cells / "random-search__run001.json").write_text("")  # empty
    (cells / "random-search__run002.json").write_text("{not json")
    (cells / "x.json").write_text('{"hello": 1}')  # foreign
    (cells / "sub.json").mkdir()  # a directory
    capsys.readouterr()

    assert main(["summarise", str(out)]) == 0
    err = capsys.readouterr().err
    for name in ("run000.json", "run001.json", "run002.json", "x.json", "sub.json"):
        assert name in err
    assert "is damaged: the file is empty" in err and "invalid JSON at line 1" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["algorithms"]["random-search"]["runs"] == [3]
    assert main(["report", str(out)]) == 0

    assert main(_argv(out, runs=4)) == 0
    captured = capsys.readouterr()
    assert "3 cells run, 1 skipped" in captured.out
    assert captured.err.count("moved to") == 5
    damaged = sorted(p.name for p in (cells / "damaged").iterdir())
    assert damaged == [
        "random-search__run000.json",
        "random-search__run001.json",
        "random-search__run002.json",
        "sub.json",
        "x.json",
    ]
    assert (out / "curves.csv").read_text() == (fresh / "curves.csv").read_text()


def test_copied_and_mislabelled_cells_count_once(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    assert main(_argv(out)) == 0
    reference = (out / "curves.csv").read_text()
    cells = out / "cells"
    shutil.copy(cells / "random-search__run000.json", cells / "random-search__run000 (copy).json")
    (cells / "random-search__run001.json").rename(cells / "random-search__run007.json")
    capsys.readouterr()
    assert main(["summarise", str(out)]) == 0
    assert "repeats random-search run 0" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["algorithms"]["random-search"]["runs"] == [0, 1]
    assert (out / "curves.csv").read_text() == reference
    assert main(_argv(out)) == 0  # nothing to recompute: the cells say who they are
    captured = capsys.readouterr()
    assert "0 cells run, 2 skipped" in captured.out
    assert "renamed to random-search__run001.json" in captured.err
    assert (out / "curves.csv").read_text() == reference


def test_a_cell_of_another_config_is_never_counted(tmp_path: Path, capsys) -> None:
    out, other = tmp_path / "r", tmp_path / "other"
    assert main(_argv(out, runs=1)) == 0
    assert main(_argv(other, runs=2, episodes=6)) == 0
    shutil.copy(
        other / "cells" / "random-search__run001.json",
        out / "cells" / "random-search__run001.json",
    )
    capsys.readouterr()
    with pytest.warns(ResultsWarning, match="computed under another config"):
        cells = ResultsStore(out).cells()
    assert [(c.algorithm, c.run) for c in cells] == [("random-search", 0)]
    assert main(_argv(out, runs=2)) == 0  # recomputed under this config, the stranger kept
    assert "1 cells run, 1 skipped" in capsys.readouterr().out
    assert (out / "cells" / "damaged" / "random-search__run001.json").exists()
    cell = json.loads((out / "cells" / "random-search__run001.json").read_text())
    assert [x for x, _ in cell["rows"]] == [2.0, 4.0]


def test_a_damaged_manifest_or_summary_is_named(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    assert main(_argv(out, runs=1)) == 0
    (out / "summary.json").write_text('{"experiment": ')
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{out / 'summary.json'} is damaged: invalid JSON" in err
    (out / "manifest.json").write_text("")
    for argv in (["summarise", str(out)], _argv(out, runs=1)):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{out / 'manifest.json'} is damaged" in err


def test_report_refuses_an_empty_curves_picture(tmp_path: Path, capsys) -> None:
    """A picture left at 0 bytes (a kill mid-write before writes were atomic) is named,
    not embedded as an empty image."""
    out = tmp_path / "r"
    assert main(_argv(out, runs=1)) == 0
    (out / "curves.png").write_bytes(b"")
    capsys.readouterr()
    assert main(["report", str(out)]) == 2
    assert "curves.png is damaged (0 bytes, not a PNG image)" in capsys.readouterr().err
    assert not (out / "report.html").exists()
    assert main(["summarise", str(out)]) == 0
    assert main(["report", str(out)]) == 0


def test_a_writer_killed_mid_write_leaves_the_old_file_whole(tmp_path: Path) -> None:
    """SIGKILL inside an atomic write (as during summarise's plot or report's page): the
    target keeps its old content, and the leftover temporary file is not a cell."""
    import signal
    import subprocess
    import sys

    target = tmp_path / "cells" / "random-search__run000.json"
    target.parent.mkdir()
    target.write_text('{"old": true}')
    code = (
        "import os, signal; from pathlib import Path; from bayesrl.utils import atomic_path\n"
        f"with atomic_path(Path({str(target)!r})) as tmp:\n"
        "    tmp.write_bytes(b'{\"new\": tr')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert result.returncode == -signal.SIGKILL
    assert target.read_text() == '{"old": true}'
    leftovers = [p.name for p in target.parent.iterdir() if p != target]
    assert len(leftovers) == 1 and leftovers[0].startswith(".random-search__run000.json.")
    assert [p.name for p in target.parent.glob("*.json")] == [target.name]


# -- nothing written before everything is checked -----------------------------------------
@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--seed", "-1"], "--seed must be a non-negative integer, got -1"),
        (["--set", "random_search.batch=0"], "random_search.batch must be a positive integer"),
        (["--set", "cma_es.sigma0=nan"], "cma_es.sigma0 must be a positive finite number"),
    ],
)
def test_runtime_failures_of_old_are_refused_before_any_write(
    extra: list[str], message: str, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "r"
    assert main([*_argv(out), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not out.exists()
    assert main(_argv(out)) == 0  # a later valid run is not refused


def test_an_out_holding_the_users_own_files_is_refused(tmp_path: Path, capsys) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "curves.csv").write_text("my,data\n")
    (out / "summary.json").write_text('{"mine": true}')
    assert main(_argv(out)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a bayesrl results directory" in err
    assert (out / "curves.csv").read_text() == "my,data\n"
    assert sorted(p.name for p in out.iterdir()) == ["curves.csv", "summary.json"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(_argv(empty)) == 0


def test_bad_out_paths_exit_2_with_one_line(tmp_path: Path, capsys) -> None:
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for out, message in (
        (a_file, "is not a directory"),
        (a_file / "below", "is not a directory"),
        (Path("/proc/bayesrl-results"), "--out /proc/bayesrl-results cannot be"),
    ):
        assert main(_argv(out)) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
    for command in ("summarise", "report"):
        assert main([command, str(a_file)]) == 2
        assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only directory")
def test_a_read_only_out_exits_2(tmp_path: Path, capsys) -> None:  # pragma: no cover
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        assert main(_argv(out)) == 2
        assert "is not writable" in capsys.readouterr().err
    finally:
        out.chmod(0o755)


# -- non-finite settings round-trip -------------------------------------------------------
def test_an_infinite_threshold_round_trips(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    assert main(_argv(out, runs=1, threshold="inf")) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["threshold"] == "inf"
    capsys.readouterr()
    assert main(["summarise", str(out)]) == 0
    assert "(solved = value >= inf;" in capsys.readouterr().out
    assert json.loads((out / "summary.json").read_text())["headline"]["threshold"] == "inf"
    assert main(_argv(out, runs=2, threshold="inf")) == 0  # the same config: resumed
    assert "1 cells run, 1 skipped" in capsys.readouterr().out
    assert main(_argv(out, runs=2)) == 2  # the default NaN threshold is another config
    assert "threshold='inf' there, 'nan' now" in capsys.readouterr().err


def test_a_directory_written_before_fingerprints_still_counts_and_resumes(
    tmp_path: Path, capsys
) -> None:
    """Older results (results/ holds some): no fingerprints, NaN stored as null."""
    out = tmp_path / "r"
    assert main(_argv(out, runs=1)) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["fingerprint"]
    manifest["config"]["threshold"] = None
    (out / "manifest.json").write_text(json.dumps(manifest))
    cell_path = out / "cells" / "random-search__run000.json"
    cell = json.loads(cell_path.read_text())
    del cell["fingerprint"]
    cell_path.write_text(json.dumps(cell))
    assert main(_argv(out, runs=2)) == 0
    assert "1 cells run, 1 skipped" in capsys.readouterr().out
    assert len(ResultsStore(out).cells()) == 2


def test_a_directory_written_before_a_key_was_added_resumes_at_the_old_value_only(
    tmp_path: Path, capsys
) -> None:
    """results/fig5.5 began before arm_dynamics and bo.bbk_states existed: a manifest without
    the added keys continues under their old values (the code before them: forward,
    own, ...) and its cells still count, with the manifest unchanged; any other value of an
    added key is another config, as is a change to a key that was always there."""
    added = get_experiment("policy-search").added_keys
    old = dict(added)
    out = tmp_path / "r"
    assert main(_argv(out, runs=1, **old)) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    for key in added:
        *parents, last = key.split(".")
        node = manifest["config"]
        for part in parents:
            node = node[part]
        del node[last]
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert main(_argv(out, runs=2, **old)) == 0
    assert "1 cells run, 1 skipped" in capsys.readouterr().out
    assert json.loads((out / "manifest.json").read_text()) == manifest
    assert len(ResultsStore(out).cells()) == 2
    assert main(_argv(out, runs=2, **{**old, "arm_dynamics": "linear"})) == 2
    assert "arm_dynamics='forward' there, 'linear' now" in capsys.readouterr().err
    assert main(_argv(out, runs=2, **{**old, "bo.bbk_states": "pooled"})) == 2
    assert "bo.bbk_states='own' there, 'pooled' now" in capsys.readouterr().err
    assert main(_argv(out, runs=2, **{**old, "gamma": 0.5})) == 2  # always there
    assert "gamma=1.0 there, 0.5 now" in capsys.readouterr().err


# -- permissions ----------------------------------------------------------------------------
@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_results_files_honour_the_umask(umask: int, tmp_path: Path) -> None:
    previous = os.umask(umask)
    try:
        assert main([*_argv(tmp_path / "r", runs=1), "--quiet"]) == 0
        assert main(["report", str(tmp_path / "r")]) == 0
    finally:
        os.umask(previous)
    files = [p for p in (tmp_path / "r").rglob("*") if p.is_file() and p.name != ".lock"]
    assert {"manifest.json", "summary.json", "curves.csv", "curves.png", "report.html"} <= {
        p.name for p in files
    }
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in files}
    assert set(modes.values()) == {0o666 & ~umask}, modes


# -- Ray stays on this machine --------------------------------------------------------------
def test_local_ray_is_bound_to_loopback(tmp_path: Path, monkeypatch) -> None:
    ray = pytest.importorskip("ray")
    seen: dict[str, Any] = {}

    class Stop(Exception):
        pass

    def fake_init(**kwargs: Any) -> None:
        from ray._private import ray_constants

        seen.update(kwargs)
        seen["env"] = os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")
        seen["clusters"] = ray_constants.ENABLE_RAY_CLUSTER
        raise Stop

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", fake_init)
    experiment = get_experiment("policy-search")
    config = apply_settings(experiment.default_config(), TINY)
    with pytest.raises(Stop):
        run_experiment(
            experiment, config, ["random-search"], 1, 0, tmp_path, backend="ray", quiet=True,
            log=lambda _: None,
        )  # fmt: skip
    assert seen["_node_ip_address"] == "127.0.0.1"
    assert seen["include_dashboard"] is False
    assert "address" not in seen
    # Ray's loopback switch was on while it started, and is restored afterwards
    assert seen["env"] == "0" and seen["clusters"] is False
    from ray._private import ray_constants

    assert ray_constants.ENABLE_RAY_CLUSTER is True


def test_every_cell_names_the_code_that_computed_it(tmp_path: Path) -> None:
    # A results directory is grown over several sessions: each cell records bayesrl's
    # version and the source tree's commit (dirty or not), and summary.json lists them.
    import subprocess

    from bayesrl import __version__

    out = tmp_path / "r"
    assert main(_argv(out, runs=2)) == 0
    import bayesrl

    package = Path(bayesrl.__file__).resolve().parent
    described = subprocess.run(
        ["git", "-C", str(package), "describe", "--always", "--abbrev=12"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    changed = subprocess.run(
        ["git", "-C", str(package), "status", "--porcelain", "--", "."],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    expected = f"{__version__} ({described}{'-dirty' if changed else ''})"
    assert [c["code"] for c in _cells(out)] == [expected, expected]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["code_per_cell"] == {
        "random-search/run0": expected,
        "random-search/run1": expected,
    }


def test_the_code_is_dirty_only_when_the_package_itself_changed(tmp_path: Path) -> None:
    # A run writing results into the checkout must not mark its own cells "-dirty": only a
    # modified or new file of the package does.
    import subprocess

    from bayesrl.experiments.store import describe_package

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", *args],
            capture_output=True, text=True, check=True,
        ).stdout.strip()  # fmt: skip

    package = tmp_path / "src" / "pkg"
    package.mkdir(parents=True)
    (package / "a.py").write_text("x = 1\n")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "summary.json").write_text("{}\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-q", "-m", "first")
    commit = git("rev-parse", "--short=12", "HEAD")
    assert describe_package(package) == commit
    (tmp_path / "results" / "summary.json").write_text('{"runs": 2}\n')
    (tmp_path / "results" / "new.json").write_text("{}\n")
    assert describe_package(package) == commit  # results changed: the code did not
    (package / "b.py").write_text("y = 2\n")
    assert describe_package(package) == f"{commit}-dirty"  # a new module
    (package / "b.py").unlink()
    (package / "a.py").write_text("x = 2\n")
    assert describe_package(package) == f"{commit}-dirty"  # a modified one
    assert describe_package(tmp_path.parent / "not-a-checkout-dir") is None


def test_the_code_is_read_when_the_run_begins(tmp_path: Path, monkeypatch: Any) -> None:
    # The commit moves on while a run goes (a session commits during a figure run): its
    # cells name the code the run started with, not the tree when the first cell ended.
    from bayesrl.experiments import runner, store

    tree = {"commit": "started"}
    monkeypatch.setattr(store, "describe_package", lambda package: tree["commit"])
    store.code_version.cache_clear()
    original = runner.execute_cell

    def commit_meanwhile(*args: Any, **kwargs: Any) -> Any:
        tree["commit"] = "committed-meanwhile"
        return original(*args, **kwargs)

    monkeypatch.setattr(runner, "execute_cell", commit_meanwhile)
    try:
        out = tmp_path / "r"
        assert main(_argv(out, runs=2)) == 0
        from bayesrl import __version__

        assert [c["code"] for c in _cells(out)] == [f"{__version__} (started)"] * 2
    finally:
        store.code_version.cache_clear()
