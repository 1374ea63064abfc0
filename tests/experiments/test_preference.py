"""The ``preference`` experiment: keys, validation, figures and a small end-to-end run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bayesrl.errors import ConfigError
from bayesrl.experiments import registry
from bayesrl.experiments.base import apply_settings, config_keys, config_to_dict
from bayesrl.experiments.preference import (
    CLAIM_RUNS,
    EXPERIMENT,
    PreferenceConfig,
    split_algorithm,
)
from bayesrl.experiments.runner import run_experiment
from bayesrl.experiments.store import ResultsStore
from bayesrl.policies.preference.queries import QuerySettings

REPO = Path(__file__).resolve().parents[2]


def test_issue_keys_exist_with_thesis_defaults() -> None:
    keys = {k.name: k for k in config_keys(PreferenceConfig)}
    for name in (
        "env",
        "K",
        "n_queries",
        "sigma_r",
        "prior_sigma",
        "n_candidates",
        "posterior_draws",
        "eval_episodes",
    ):
        assert name in keys and keys[name].doc, name
    assert keys["sigma_r"].default == 1.0
    assert keys["prior_sigma"].default ** 2 == pytest.approx(2.0)
    assert keys["prior_mu"].default == 0.0


def test_bad_settings_raise_config_errors() -> None:
    config = EXPERIMENT.default_config()
    with pytest.raises(ConfigError, match="n_queries"):
        apply_settings(config, {"n_queries": "0"})
    with pytest.raises(ConfigError, match="K"):
        apply_settings(config, {"K": "-1"})
    with pytest.raises(ConfigError, match="env"):
        apply_settings(config, {"env": "maze"})
    with pytest.raises(ConfigError, match="eval_every"):
        apply_settings(config, {"n_queries": "5", "eval_every": "10"})
    with pytest.raises(ConfigError, match="unknown algorithm"):
        EXPERIMENT.check_algorithms(["ebc@maze"])


def test_ebc_ratio_is_exact_by_default_the_thesis_in_its_figures_and_old_results_continue() -> None:
    keys = {k.name: k for k in config_keys(PreferenceConfig)}
    assert keys["ebc_ratio"].default == "predictive" and keys["ebc_ratio"].doc
    assert QuerySettings().ebc_ratio == "predictive"
    for figure in (*registry.figures().values(), *CLAIM_RUNS):
        if figure.experiment == "preference":  # the thesis's figures run the thesis's EBC
            assert figure.settings["ebc_ratio"] == "prior", figure.id
    assert EXPERIMENT.added_keys["ebc_ratio"] == "prior"
    config = apply_settings(EXPERIMENT.default_config(), {"ebc_ratio": "predictive"})
    assert config.query_settings().ebc_ratio == "predictive"
    with pytest.raises(ConfigError, match="ebc_ratio"):
        apply_settings(EXPERIMENT.default_config(), {"ebc_ratio": "posterior"})
    # results/fig6.1 was begun before the key existed: it continues at the thesis's ratio only.
    figure = registry.get_figure("fig6.1")
    store = ResultsStore(REPO / "results" / "fig6.1")
    for ratio, compatible in (("prior", True), ("predictive", False)):
        settings = {**figure.settings, "ebc_ratio": ratio}
        manifest = {
            "experiment": "preference",
            "seed": 0,
            "config": config_to_dict(apply_settings(EXPERIMENT.default_config(), settings)),
        }
        if compatible:
            store.check_compatible(manifest, added_keys=EXPERIMENT.added_keys)
        else:
            with pytest.raises(ConfigError, match="ebc_ratio='prior' there, 'predictive' now"):
                store.check_compatible(manifest, added_keys=EXPERIMENT.added_keys)


def test_figures_are_registered_with_both_panels() -> None:
    fig61, fig62 = registry.get_figure("fig6.1"), registry.get_figure("fig6.2")
    assert {split_algorithm(a, "x")[1] for a in fig61.algorithms} == {"acrobot", "mountain-car"}
    assert {split_algorithm(a, "x")[1] for a in fig62.algorithms} == {"cartpole", "bicycle"}
    assert {split_algorithm(a, "x")[0] for a in fig61.algorithms} >= {"random", "qbd", "ebc"}
    assert split_algorithm("qbd", "acrobot") == ("qbd", "acrobot")


def test_small_run_writes_curves_and_baseline_returns(tmp_path: Path) -> None:
    config = apply_settings(
        EXPERIMENT.default_config(),
        {"n_queries": 2, "eval_every": 1, "eval_episodes": 2, "baseline_policies": 8},
    )
    report = run_experiment(
        EXPERIMENT,
        config,
        ["pairwise-gp", "pairwise-gp@cartpole"],
        runs=1,
        seed=0,
        out=tmp_path,
        quiet=True,
        log=lambda _: None,
    )
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert report.ran == 2
    curve = summary["algorithms"]["pairwise-gp"]["curve"]
    assert [p["x"] for p in curve] == [0.0, 1.0, 2.0]
    headline = summary["headline"]
    assert set(headline["expert_return"]) == {"mountain-car", "cartpole"}
    # The hand-designed targets beat prior policies by far (mountain car: about -120 vs -380).
    for env in ("mountain-car", "cartpole"):
        assert headline["expert_return"][env] > headline["random_policy_return"][env] + 50
    assert headline["pairwise-gp"]["seconds_per_query_mean"] > 0


@pytest.mark.parametrize(
    ("eval_every", "dies_at"),
    [(1, 3), (2, 2)],
    ids=["killed-at-x2-saved-at-x1", "killed-at-x2-saved-at-the-prior"],
)
def test_a_killed_cell_resumes_from_its_last_curve_point_to_the_same_numbers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, eval_every: int, dies_at: int
) -> None:
    """A run killed mid-cell leaves partial/<cell>.pkl; the next run goes on from it and
    stores exactly the cell an uninterrupted run stores (the dialogue's data, posterior and
    randomness are all in the save), then deletes the save. Killed while evaluating its
    ``dies_at``-th curve point, so the last save is the point before (the prior, with
    eval_every=2)."""
    from bayesrl.errors import CellsFailed
    from bayesrl.experiments import preference

    config = apply_settings(
        EXPERIMENT.default_config(),
        {
            "n_queries": 4,
            "eval_every": str(eval_every),
            "eval_episodes": 2,
            "baseline_policies": 4,
            "posterior_draws": 20,
            "tune": 20,
            "bank_size": 4,
            "expert_sims": 2,
        },
    )
    logged: list[str] = []

    def run(out: Path) -> None:
        run_experiment(EXPERIMENT, config, ["qbd"], 1, 0, out, quiet=True, log=logged.append)

    def stored(out: Path) -> dict:
        return json.loads((out / "cells" / "qbd__run000.json").read_text())

    run(tmp_path / "whole")
    whole = stored(tmp_path / "whole")

    evaluate, calls = preference.evaluate_policy, []

    def killed(*args: object, **kwargs: object) -> float:
        calls.append(1)
        if len(calls) == dies_at:
            raise KeyboardInterrupt("killed")
        return evaluate(*args, **kwargs)  # type: ignore[arg-type]

    out = tmp_path / "resumed"
    monkeypatch.setattr(preference, "evaluate_policy", killed)
    with pytest.raises((CellsFailed, KeyboardInterrupt)):
        run(out)
    partial = out / "partial" / "qbd__run000.pkl"
    assert partial.exists() and not (out / "cells" / "qbd__run000.json").exists()
    monkeypatch.setattr(preference, "evaluate_policy", evaluate)
    logged.clear()
    run(out)
    assert logged == [f"resuming from their saves in {out / 'partial'}: qbd run 0"]
    resumed = stored(out)
    assert not partial.exists()
    assert resumed["rows"] == whole["rows"]
    assert [x for x, _ in whole["rows"]] == list(range(0, 5, eval_every))
    for key in ("final_value", "expert_return", "random_policy_return", "r_hat_max"):
        assert resumed["metrics"][key] == whole["metrics"][key], key
    assert resumed["metrics"]["resumes"] == 1 and whole["metrics"]["resumes"] == 0
    assert resumed["metrics"]["code_started"] == resumed["code"]


def test_a_partial_cell_of_another_cell_or_unreadable_is_set_aside(tmp_path: Path) -> None:
    import os
    import pickle

    from bayesrl.errors import ResultsWarning
    from bayesrl.experiments.base import CellState

    path = tmp_path / "x.pkl"
    state = CellState(path, {"algorithm": "qbd", "run": 0}, "v1")
    state.save({"n": 3, "theta": np.arange(3.0)})
    assert path.read_bytes()[:2] == b"\x1f\x8b"  # gzip-compressed
    later = CellState(path, {"algorithm": "qbd", "run": 0}, "v2")
    loaded = later.load()
    assert loaded["n"] == 3 and loaded["theta"].tolist() == [0.0, 1.0, 2.0]
    assert later.resumes == 1 and later.first_code == "v1"
    with pytest.warns(ResultsWarning, match="belongs to"):
        assert CellState(path, {"algorithm": "qbd", "run": 1}).load() is None
    assert not path.exists() and (tmp_path / "x.pkl.rejected").exists()

    # A save from before compression (a plain pickle) still loads.
    record = {"format": 1, "key": {"run": 0}, "seconds": 2.0, "resumes": 0, "payload": [7]}
    path.write_bytes(pickle.dumps(record))
    assert CellState(path, {"run": 0}).load() == [7]

    class RunsCode:  # what a hostile pickle does: call a global on load
        def __reduce__(self) -> tuple:
            return (os.system, ("echo unpickled > " + str(tmp_path / "ran"),))

    path.write_bytes(pickle.dumps({"format": 1, "payload": RunsCode()}))
    with pytest.warns(ResultsWarning, match="posix.system is not allowed|os.system"):
        assert CellState(path, {"algorithm": "qbd", "run": 0}).load() is None
    assert not (tmp_path / "ran").exists()


def test_a_save_that_cannot_be_restored_is_set_aside_and_the_generators_set_back(
    tmp_path: Path,
) -> None:
    from bayesrl.errors import ResultsWarning
    from bayesrl.experiments.base import CellState

    path = tmp_path / "x.pkl"
    CellState(path, {"run": 0}).save({"n": 3})
    rng = np.random.default_rng(1)
    before = rng.bit_generator.state
    assert CellState(path, {"run": 0}).resume(lambda saved: saved["n"] + rng.random(), rng) > 3
    assert rng.bit_generator.state != before  # a restore that works keeps what it drew

    CellState(path, {"run": 0}).save({"n": 3})
    before = rng.bit_generator.state

    def broken(saved: dict) -> float:
        rng.random(5)  # moves the generator, then finds the save is not this code's
        return saved["missing"]

    with pytest.warns(ResultsWarning, match="cannot be restored .KeyError: 'missing'"):
        assert CellState(path, {"run": 0}).resume(broken, rng) is None
    assert rng.bit_generator.state == before
    assert not path.exists() and (tmp_path / "x.pkl.rejected").exists()
    assert CellState(path, {"run": 0}).resume(broken, rng) is None  # no save: nothing to do
