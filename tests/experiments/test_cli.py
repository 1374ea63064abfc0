"""The ``bayesrl`` command line: commands, exit codes and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bayesrl.experiments import cli
from bayesrl.experiments.cli import _results_table, main

FAST = [
    "--set",
    "env=cartpole",
    "--set",
    "episodes=16",
    "--set",
    "eval_every=8",
    "--set",
    "eval_episodes=2",
]


def test_list_names_experiments_envs_and_figures(capsys) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for word in ("policy-search", "olpomdp", "q-cmac", "lspi", "cma-es", "random-search", "ppo"):
        assert word in out
    assert "bayesrl/Bicycle-v0" in out
    assert "fig5.6" in out
    assert "fig4.5" in out and "not yet" not in out
    assert "roles" in out and "bayesrl/TacticalBattle-v0" in out


def test_show_prints_keys_types_defaults_and_meaning(capsys) -> None:
    assert main(["show", "policy-search"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("episodes "))
    assert "int" in line and "200" in line and "Evaluation budget" in line
    assert any(ln.startswith("cma_es.sigma0") for ln in out.splitlines())


def test_run_writes_results_and_prints_a_table(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    argv = [
        "run",
        "policy-search",
        "--algorithms",
        "random-search",
        "--runs",
        "2",
        "--quiet",
        "--out",
        str(out),
        *FAST,
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "random-search" in printed and "2 cells run, 0 skipped" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["episodes"] == 16
    assert main(argv) == 0
    assert "0 cells run, 2 skipped" in capsys.readouterr().out


BAD = [
    (["run", "nope"], "unknown experiment 'nope'; expected one of"),
    (
        ["run", "policy-search", "--algorithms", "dqn"],
        "unknown algorithm 'dqn' for experiment 'policy-search'",
    ),
    (["run", "policy-search", "--set", "episodes=lots"], "episodes='lots' is not an integer"),
    (["run", "policy-search", "--set", "gamma=2"], r"gamma must lie in [0.0, 1.0], got 2.0"),
    (["run", "policy-search", "--set", "colour=red"], "unknown key 'colour'"),
    (["run", "policy-search", "--set", "episodes"], "--set expects key=value, got 'episodes'"),
    (["run", "policy-search", "--runs", "0"], "--runs must be a positive integer, got 0"),
    (
        ["run", "policy-search", "--backend", "dask"],
        "--backend must be one of local, ray, got 'dask'",
    ),
    (["reproduce", "fig9.9"], "unknown figure 'fig9.9'"),
    (["run", "roles", "--set", "prior=expert:9"], "prior='expert:9' is not understood"),
    (["run", "roles", "--set", "map=7"], "map must be one of [1, 2, 3, 4, 5], got 7"),
    # issue 14: accepted without a word, or a traceback, before
    *(
        (["run", "policy-search", "--set", f"cma_es.sigma0={v}"], "cma_es.sigma0 must be a")
        for v in ("-1", "inf", "0", "nan")
    ),
    (["run", "policy-search", "--set", "cma_es.popsize=-3"], "cma_es.popsize must be 0"),
    (
        ["run", "policy-search", "--set", "episodes=1000000000000"],
        "episodes / eval_every must give at most 10000 curve points",
    ),
    (["reproduce", "fig5.6", "--quick", "--runs", "0"], "--runs must be a positive integer"),
    (["run", "policy-search", "--algorithms", ""], "--algorithms names no algorithm: ''"),
    (["run", "policy-search", "--algorithms", ","], "--algorithms names no algorithm: ','"),
    (
        ["run", "policy-search", "--algorithms", "mboa-hand", "--set", "env=cartpole"],
        "algorithm 'mboa-hand' does not apply here: env='cartpole' has no hand-constructed",
    ),
    (["run", "policy-search", "--memory-budget", "0"], "--memory-budget must be a size"),
    (["run", "policy-search", "--seed", "-3"], "--seed must be a non-negative integer, got -3"),
]


@pytest.mark.parametrize(("argv", "message"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(
    argv, message, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "never"
    assert main([*argv, "--out", str(out)] if argv[0] in ("run", "reproduce") else argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not out.exists()


def test_out_holding_another_config_is_refused(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    base = [
        "run",
        "policy-search",
        "--algorithms",
        "random-search",
        "--quiet",
        "--out",
        str(out),
        *FAST,
    ]
    assert main(base) == 0
    before = sorted(p.name for p in out.rglob("*"))
    assert main([*base, "--set", "gamma=0.5"]) == 2
    err = capsys.readouterr().err
    assert "holds results of a different config: gamma=1.0 there, 0.5 now" in err
    assert sorted(p.name for p in out.rglob("*")) == before
    assert main([*base, "--seed", "3"]) == 2
    assert "holds results of seed=0, not 3" in capsys.readouterr().err


def test_summarise_rebuilds_the_summary_from_the_cells_present(tmp_path: Path, capsys) -> None:
    """An interrupted run: summary.json is rebuilt from the cells that finished, with the
    manifest's config (a non-default key survives the JSON round trip)."""
    out = tmp_path / "r"
    argv = ["run", "policy-search", "--algorithms", "random-search,cma-es", "--runs", "2"]
    assert main([*argv, "--quiet", "--out", str(out), *FAST, "--set", "gamma=0.9"]) == 0
    full = json.loads((out / "summary.json").read_text())
    (out / "cells" / "cma-es__run001.json").unlink()
    (out / "summary.json").unlink()
    capsys.readouterr()
    assert main(["summarise", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "3 cells in" in printed and "cma-es" in printed
    rebuilt = json.loads((out / "summary.json").read_text())
    assert rebuilt["config"]["gamma"] == 0.9
    assert len(rebuilt["algorithms"]["cma-es"]["runs"]) == 1
    assert rebuilt["algorithms"]["random-search"] == full["algorithms"]["random-search"]
    assert main(["summarise", str(tmp_path / "none")]) == 2
    assert "is not a results directory" in capsys.readouterr().err


def test_report_on_a_directory_without_results_exits_2(tmp_path: Path, capsys) -> None:
    assert main(["report", str(tmp_path)]) == 2
    assert "holds no summary.json" in capsys.readouterr().err


def test_reproduce_quick_uses_the_figure_settings(tmp_path: Path, capsys, monkeypatch) -> None:
    from bayesrl.experiments import registry

    figure = registry.get_figure("fig5.6")
    small = type(figure)(**{**figure.__dict__, "algorithms": ("random-search",), "quick_runs": 1})
    monkeypatch.setitem(registry.figures(), "fig5.6", small)
    assert main(["reproduce", "fig5.6", "--quick", "--quiet", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["config"]["env"] == "cartpole"
    assert summary["config"]["episodes"] == figure.quick_settings["episodes"]


def test_demo_writes_table_plots_and_report(tmp_path: Path, capsys, monkeypatch) -> None:
    from bayesrl.experiments import demo

    monkeypatch.setattr(
        demo,
        "DEMO_RUNS",
        (
            demo.DemoRun(
                "policy-search",
                ("random-search", "cma-es"),
                {"env": "cartpole", "episodes": 16, "eval_every": 8, "eval_episodes": 2},
            ),
        ),
    )
    assert main(["demo", "--quiet", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "bayesrl/CartPole-v0" in out and "cma-es" in out and "demo wall time" in out
    report = tmp_path / "policy-search" / "report.html"
    assert report.exists() and (tmp_path / "policy-search" / "curves.png").exists()
    assert out.rstrip().endswith(str(report))  # the demo ends with the reports' paths


def test_console_script_is_installed() -> None:
    result = subprocess.run(
        [str(Path(sys.executable).parent / "bayesrl"), "--help"], capture_output=True, text=True
    )
    assert result.returncode == 0
    for command in ("list", "show", "run", "reproduce", "report", "demo"):
        assert command in result.stdout


def test_the_default_algorithms_are_those_that_apply(monkeypatch) -> None:
    """``run policy-search`` without --algorithms crashed on mboa-hand off mountain car."""
    from bayesrl.experiments import registry
    from bayesrl.experiments.base import apply_settings

    experiment = registry.get_experiment("policy-search")
    seen: list[list[str]] = []
    monkeypatch.setattr(cli, "run_experiment", lambda e, c, chosen, **kw: seen.append(chosen))
    monkeypatch.setattr(cli, "_print_report", lambda report: None)
    assert main(["run", "policy-search", "--set", "env=cartpole"]) == 0
    assert main(["run", "policy-search", "--set", "env=mountain-car"]) == 0
    assert (
        main(["run", "policy-search", "--set", "env=arm", "--set", "bo.model_features=hand"]) == 0
    )
    assert seen[0] == [a for a in experiment.algorithms if a != "mboa-hand"]
    assert seen[1] == list(experiment.algorithms)
    assert "mboa" not in seen[2] and "mboa-bbk" not in seen[2] and "boa-bbk" in seen[2]
    config = apply_settings(experiment.default_config(), {"env": "arm"})
    assert experiment.check_algorithms(seen[0], config) == seen[0]


def test_the_solved_columns_appear_only_where_there_is_a_solved_return() -> None:
    point = {"mean": -90.0, "iqm": -89.5, "ci95_low": -93.0, "ci95_high": -87.0}
    summary = {
        "algorithms": {"hb-mtrl": {"curve": [point], "runs": [0, 1]}},
        "headline": {"hb-mtrl": {"steps_to_optimal": 55.0}},
        "x_label": "test episode",
    }
    table = _results_table(summary)
    assert "solved" not in table and "never" not in table
    assert "-89.5" in table and "[-93.0, -87.0]" in table
    summary["headline"] = {
        "threshold": -200.0,
        "hb-mtrl": {"median_episodes_to_threshold": 30.0, "fraction_reaching_threshold": 0.5},
    }
    table = _results_table(summary)
    row = next(line for line in table.splitlines() if line.startswith("hb-mtrl"))
    assert row.split()[-2:] == ["30", "50%"]
    assert "(solved = value >= -200.0; x = test episode)" in table


def test_the_table_widens_to_the_longest_algorithm_name() -> None:
    """Preference cells are named ``strategy@domain``: ``pairwise-gp@mountain-car`` is longer
    than the 16 characters the column had, which pushed its numbers out of line."""
    point = {"mean": -215.5, "iqm": -215.5, "ci95_low": -215.5, "ci95_high": -215.5}
    names = ("pairwise-gp@mountain-car", "qbd@acrobot")
    summary = {
        "algorithms": {name: {"curve": [point], "runs": [0]} for name in names},
        "headline": {},
        "x_label": "queries",
    }
    lines = _results_table(summary).splitlines()
    ends = {line.index("]") + 1 for line in lines[1:3]}
    assert len(ends) == 1 and lines[0].index("interval") + len("interval") == ends.pop()
