"""The HTML report: self-contained, with diagnostics that flag what fails the thresholds."""

from __future__ import annotations

from pathlib import Path

import arviz as az
import numpy as np
import pytest

from bayesrl.experiments.base import apply_settings
from bayesrl.experiments.registry import get_experiment
from bayesrl.experiments.runner import run_experiment
from bayesrl.reports.html import posterior_diagnostics, write_report


@pytest.fixture
def results(tmp_path: Path) -> Path:
    experiment = get_experiment("policy-search")
    config = apply_settings(
        experiment.default_config(), {"episodes": 16, "eval_every": 8, "eval_episodes": 2}
    )
    run_experiment(
        experiment,
        config,
        ["random-search"],
        runs=2,
        seed=0,
        out=tmp_path,
        quiet=True,
        log=lambda _: None,
    )
    return tmp_path


def _good_posterior(rng) -> az.InferenceData:
    return az.from_dict(
        posterior={
            "mu": rng.normal(size=(4, 1000)),
            "sigma": np.exp(rng.normal(size=(4, 1000)) * 0.1),
        },
        sample_stats={"diverging": np.zeros((4, 1000), dtype=bool)},
    )


def _bad_posterior(rng) -> az.InferenceData:
    stuck = rng.normal(size=(4, 200)) + np.arange(4)[:, None]  # chains disagree: r_hat >> 1.01
    diverging = np.zeros((4, 200), dtype=bool)
    diverging[0, :3] = True
    return az.from_dict(posterior={"mu": stuck}, sample_stats={"diverging": diverging})


def test_diagnostics_of_a_good_and_a_bad_posterior() -> None:
    rng = np.random.default_rng(0)
    _, divergences, failures = posterior_diagnostics(_good_posterior(rng))
    assert divergences == 0 and failures == []
    _, divergences, failures = posterior_diagnostics(_bad_posterior(rng))
    assert divergences == 3
    assert any(f.startswith("mu: r_hat") for f in failures)
    assert any(f.startswith("mu: ess_bulk") for f in failures)
    assert "3 divergent transitions" in failures


def test_report_without_posteriors(results: Path) -> None:
    page = write_report(results).read_text()
    assert page.startswith("<!DOCTYPE html>")
    assert "data:image/png;base64," in page and 'src="http' not in page
    assert "random-search" in page and "stores no posteriors" in page


def test_report_flags_failing_posteriors_at_the_top(results: Path) -> None:
    rng = np.random.default_rng(1)
    (results / "posteriors").mkdir()
    _good_posterior(rng).to_netcdf(results / "posteriors" / "good.nc")
    _bad_posterior(rng).to_netcdf(results / "posteriors" / "bad.nc")
    page = write_report(results).read_text()
    flags = page.index('class="flags"')
    assert flags < page.index("Learning curves")
    assert "bad — mu: r_hat" in page and "bad — 3 divergent transitions" in page
    assert "good —" not in page
    assert page.count("trace plot") == 2 and page.count("rank plot") == 2
    assert 'class="bad"' in page


def test_report_table_has_mean_iqm_and_one_interval_column(results: Path) -> None:
    page = write_report(results).read_text()
    header = page[page.index("<h2>Summary</h2>") :].split("</tr>")[0]
    assert header.count("interval") == 1 and "final IQM" in header and "final mean" in header
    # The headline's final_value_mean repeats the final mean: it is left out.
    assert "final_value_mean" not in header
    assert "stratified-bootstrap" in page


def test_one_chain_is_flagged_once_not_logged_per_variable(capfd) -> None:
    # ArviZ logs "Shape validation failed" for every variable of a one-chain posterior; the
    # report says it once, in its list of failures, and prints nothing; a constant variable
    # raises no RuntimeWarning.
    import warnings

    rng = np.random.default_rng(0)
    idata = az.from_dict(
        posterior={"a": rng.normal(size=(1, 200)), "b": rng.normal(size=(1, 200, 3)),
                   "c": np.ones((1, 200))}
    )  # fmt: skip
    capfd.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        table, divergences, failures = posterior_diagnostics(idata)
    out, err = capfd.readouterr()
    assert "Shape validation" not in out + err
    assert failures.count("one chain: R-hat is undefined (run 2 or more chains)") == 1
    assert divergences == 0 and len(table) == 5
