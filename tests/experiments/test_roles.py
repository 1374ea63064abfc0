"""The ``roles`` experiment (ch. 4): config keys, tiny runs, stored posteriors, figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bayesrl.envs.battle import BattleCore
from bayesrl.errors import ConfigError
from bayesrl.experiments.base import apply_settings
from bayesrl.experiments.cli import main
from bayesrl.experiments.registry import get_figure
from bayesrl.experiments.roles import FIGURES, RolesConfig, describe_roles, run_cell

TINY = {
    "episodes": 10,
    "episodes_per_iteration": 10,
    "mcmc_draws": 10,
    "tune": 10,
    "max_treedepth": 2,
    "eval_episodes": 5,
    "final_eval_episodes": 20,
    "expert_episodes": 10,
}


def test_issue_keys_exist() -> None:
    names = set(RolesConfig.__dataclass_fields__)
    assert {
        "map",
        "prior",
        "expert_episodes",
        "episodes",
        "episodes_per_iteration",
        "mcmc_draws",
        "max_roles",
        "sigma",
        "alpha",
        "frozen_roles",
    } <= names


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("map", "6", "map must be one of"),
        ("prior", "expert", "prior='expert' is not understood"),
        ("prior", "bps:0", "prior='bps:0' is not understood"),
        ("sigma", "0", "sigma must be a positive number"),
        ("olpomdp_trace_decay", "1", "olpomdp_trace_decay must lie in"),
        ("estimator", "fancy", "estimator must be one of ordinary, weighted, auto"),
    ],
)
def test_bad_settings(key: str, value: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        apply_settings(RolesConfig(), {key: value})


def test_learning_from_the_expert_alone_wins_map_1() -> None:
    config = apply_settings(
        RolesConfig(),
        {
            **TINY,
            "map": 1,
            "episodes": 0,
            "expert_episodes": 20,
            "mcmc_draws": 30,
            "tune": 30,
            "max_treedepth": 3,
        },
    )
    cell = run_cell(config, "bps", np.random.default_rng(0))
    assert [x for x, _ in cell.rows] == [0.0]
    assert cell.metrics["win_rate_before"] <= 0.1
    assert cell.metrics["win_rate"] >= 0.85
    assert "ballista5" in cell.metrics["roles"]
    assert set(cell.posteriors) == {"final"}


def test_transfer_cell_learns_the_source_first_and_curves_count_target_battles() -> None:
    config = apply_settings(
        RolesConfig(), {**TINY, "map": 4, "prior": "expert:1", "estimator": "auto"}
    )
    cell = run_cell(config, "bps", np.random.default_rng(1))
    assert [x for x, _ in cell.rows] == [0.0, 10.0]
    assert set(cell.posteriors) == {"source", "final"}
    assert "ballista5" in cell.metrics["source_roles"]
    assert cell.metrics["partition_mode_frequency"] > 0
    # The weights behind each map's last Û: the source's expert battles, then the target's.
    assert cell.metrics["source_importance_episodes"] == config.expert_episodes
    assert cell.metrics["importance_episodes"] == 10
    assert 1 <= cell.metrics["importance_ess"] <= 10 * (1 + 1e-9)
    # estimator=auto: ordinary on the expert's battles, weighted on BPS's own.
    assert cell.metrics["source_estimator"] == "ordinary"
    assert cell.metrics["estimator"] == "weighted"


def test_reference_lines_and_olpomdp() -> None:
    config = apply_settings(RolesConfig(), {**TINY, "map": 1, "episodes": 20})
    expert = run_cell(config, "expert", np.random.default_rng(2))
    random = run_cell(config, "random", np.random.default_rng(2))
    assert [x for x, _ in expert.rows] == [0.0, 10.0, 20.0]
    assert expert.metrics["win_rate"] >= 0.9 > 0.2 >= random.metrics["win_rate"]
    olpomdp = run_cell(config, "olpomdp", np.random.default_rng(3))
    assert [x for x, _ in olpomdp.rows] == [0.0, 10.0, 20.0]
    assert 0.0 <= olpomdp.metrics["win_rate"] <= 1.0


def test_describe_roles_names_units_by_type() -> None:
    assert describe_roles(BattleCore(1), [2, 2, 0, 0, 0, 1]) == (
        "archer0 archer1 | archer2 archer3 archer4 | ballista5"
    )


def test_cli_run_writes_curves_summary_posteriors_and_report(tmp_path: Path) -> None:
    out = tmp_path / "roles"
    settings = [f"{k}={v}" for k, v in {**TINY, "map": 1}.items()]
    argv = ["run", "roles", "--algorithms", "bps-single,random", "--quiet", "--out", str(out)]
    for s in settings:
        argv += ["--set", s]
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert "win_rate" in summary["per_run_metrics"]["bps-single"]["run0"]
    assert summary["per_run_metrics"]["bps-single"]["run0"]["roles"].count("|") == 0
    assert list((out / "posteriors").glob("*.nc"))
    assert main(["report", str(out)]) == 0
    assert "log_expected_return" in (out / "report.html").read_text()


def test_figures_are_registered() -> None:
    assert [f.id for f in FIGURES] == ["fig4.5", "fig4.6", "fig4.7", "fig4.8"]
    assert get_figure("fig4.5").settings["prior"] == "expert:1"
    assert get_figure("fig4.8").settings["prior"] == "bps:1"


def test_a_killed_bps_cell_resumes_from_its_last_inference_to_the_same_numbers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Killed in an inference, a BPS cell leaves partial/<cell>.pkl with its state after the
    inference before; the next run goes on from it. Killed once in the source phase of
    prior=bps:1 (2 inferences on map 1) and once in the target phase (1 on map 2, so the
    save is the one before the target's first battle, with the source's posterior in it),
    the third run stores the cell an uninterrupted run stores: curve, win rate, roles,
    importance weights and both posteriors."""
    import arviz as az

    from bayesrl.errors import CellsFailed
    from bayesrl.experiments.roles import EXPERIMENT
    from bayesrl.experiments.runner import run_experiment
    from bayesrl.policies.bps import BayesianPolicySearch

    settings = {"map": 2, "prior": "bps:1", "prior_episodes": 20, "episodes": 10}
    config = apply_settings(RolesConfig(), {**TINY, **settings})
    partial = tmp_path / "resumed" / "partial" / "bps__run000.pkl"

    def run(out: Path) -> dict:
        run_experiment(EXPERIMENT, config, ["bps"], 1, 0, out, quiet=True, log=lambda _: None)
        return json.loads((out / "cells" / "bps__run000.json").read_text())

    whole = run(tmp_path / "whole")
    infer, calls = BayesianPolicySearch.infer, []

    def killed_at(n: int) -> None:
        calls.clear()

        def killed(self: BayesianPolicySearch, *args: object, **kwargs: object) -> object:
            calls.append(1)
            if len(calls) == n:
                raise KeyboardInterrupt("killed")
            return infer(self, *args, **kwargs)  # type: ignore[arg-type]

        monkeypatch.setattr(BayesianPolicySearch, "infer", killed)
        with pytest.raises((CellsFailed, KeyboardInterrupt)):
            run(tmp_path / "resumed")
        assert (
            partial.exists() and not (tmp_path / "resumed" / "cells" / "bps__run000.json").exists()
        )

    killed_at(2)  # in the source phase: saved after the first source inference
    assert pickle_phase(partial) == "source"
    killed_at(2)  # resumed: the second source inference, then killed in the target's first
    assert pickle_phase(partial) == "target"
    monkeypatch.setattr(BayesianPolicySearch, "infer", infer)
    resumed = run(tmp_path / "resumed")
    assert not partial.exists()
    assert resumed["rows"] == whole["rows"]
    assert [x for x, _ in whole["rows"]] == [0.0, 10.0]
    volatile = {"resumes", "code_started"}
    assert {k: v for k, v in resumed["metrics"].items() if k not in volatile} == {
        k: v for k, v in whole["metrics"].items() if k not in volatile
    }
    assert resumed["metrics"]["resumes"] == 2 and whole["metrics"]["resumes"] == 0
    assert resumed["posteriors"] == whole["posteriors"] and len(whole["posteriors"]) == 2
    for name in whole["posteriors"]:
        a, b = (az.from_netcdf(tmp_path / d / name) for d in ("whole", "resumed"))
        assert a.posterior.equals(b.posterior), name  # values and coords; not created_at


def pickle_phase(path: Path) -> str:
    """The phase a roles cell's save is in."""
    import gzip
    import pickle

    return str(pickle.loads(gzip.decompress(path.read_bytes()))["payload"]["phase"])
