"""Execute ``notebooks/ch6_preference_queries.ipynb`` at its smoke settings; check its numbers."""

from __future__ import annotations

from pathlib import Path

import pytest
from scipy import stats

from tests.test_notebooks import run_notebook

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "ch6_preference_queries.ipynb"


def test_ch6_notebook_numbers() -> None:
    results = run_notebook(NOTEBOOK)
    assert results["smoke_test"] is True
    # The expert's target (energy pumping, about -120) against prior policies (about -380).
    assert results["target_return"] > -160.0
    assert results["random_policy_return"] < -300.0
    # The drawn query: the printed preference is the probit of the two dissimilarities.
    p = stats.norm.cdf(results["query_d_j"] - results["query_d_i"])
    assert results["query_p_prefer_i"] == pytest.approx(p, rel=1e-9)
    assert results["query_disagreement"] > 0.0
    # Every posterior update mixed. Measured with the former default (SMC, 2 x 150 particles):
    # R-hat at most 1.07 and bulk ESS at least 27 over all updates of both learners; 1.02 for
    # QBD. The default is now nutpie, 2 x 500 draws, which mixes at least as well.
    for strategy in ("random", "ebc"):
        assert results[f"{strategy}_r_hat_max"] < 1.2
        assert results[f"{strategy}_ess_bulk_min"] > 15
        assert results[f"{strategy}_seconds_per_query"] > 0
        # Returns of a mountain-car policy capped at 400 steps; the prior's MAP never reaches
        # the goal (-400). Eight queries are too few for the return to move reliably
        # (measured -400 and -387), so the behavioural check below carries the weight.
        assert results[f"{strategy}_first_value"] == -400.0
        assert -400.0 <= results[f"{strategy}_final_value"] < -100.0
    assert results["qbd_posterior_r_hat_max"] < 1.2
    # After 8 QBD queries the MAP policy acts like the target on more of P̂0 (0.47 -> 0.89).
    assert results["agreement_qbd_map"] > results["agreement_prior_map"] + 0.25
    # The person-in-the-loop section, with the automated expert standing in: every answer is
    # on file, the file's y are the learner's data, and resuming from it rebuilds the posterior.
    assert results["human_answers"] == 3
    assert results["human_responses"] == results["human_file_y"]
    assert set(results["human_file_y"]) <= {0, 1}
    assert results["human_resume_identical"] is True
    assert results["human_r_hat_max"] < 1.2
