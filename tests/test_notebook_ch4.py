"""Execute ``notebooks/ch4_role_discovery.ipynb`` at SMOKE_TEST settings; check its numbers."""

from __future__ import annotations

import math
from pathlib import Path

from tests.test_notebooks import NOTEBOOKS, run_notebook

NOTEBOOK: Path = NOTEBOOKS / "ch4_role_discovery.ipynb"


def test_ch4_notebook() -> None:
    """Measured at the smoke settings (20 expert battles on map 1, one chain of 30 draws after
    30 tuning steps, NUTS tree depth 3, 20 battles on map 4 in one iteration, 50 fresh battles
    per score) at SEED 2012:

    - map 1: expert wins 1.00, random (θ = 0) 0.06, the policy learnt from the expert 0.96,
      mean return 15.2 against the random policy's −2.9;
    - the partition selected and the posterior mode: archers | ballista, the mode's frequency
      1.00; P(two archers share a role), mean over the 10 pairs, 1.00; P(an archer shares the
      ballista's role) 0.00; log Û bulk ESS 9.2 of 30 draws, split R-hat 1.23;
    - map 4 (expert 18.4, random −5.1): the transferred policy's first score 16.1, its final
      16.5 (win rate 0.92), BPS-Single −4.4 and BPS-Independent −4.1, both winning 0.00.

    At SEED 2013 (with 10-battle iterations on map 4) the numbers were alike (learnt win rate
    0.96, archer pairs 0.91, mode frequency 0.77) but the transfer run ended at 7.7 (win rate
    0.26): the argmax-Û draw can be worse than the transferred start, so the final transfer
    return is only required to beat both baselines. A prototype with another random stream
    found 3 roles (archers in two groups, the ballista alone) with the archer-pair mean at 0.44,
    so the archers are only required to share more often than an archer and the ballista do.
    Sampler outputs vary between runs even at a fixed seed (see the notebook), hence the margins.
    """
    results = run_notebook(NOTEBOOK)
    assert results["smoke_test"] is True
    # Map 1: the expert wins, θ = 0 rarely does; after learning from the expert BPS wins too.
    assert results["expert_win_rate"] >= 0.9
    assert results["random_win_rate"] <= 0.15
    assert results["learnt_win_rate"] >= 0.8
    assert results["learnt_return"] > 10.0
    # Roles: the ballista (the only siege unit) plays alone; archers share roles.
    assert results["ballista_alone"] is True
    assert 2 <= results["n_roles"] <= 3
    assert results["coassignment_archer_ballista_mean"] < 0.1
    assert results["coassignment_archers_mean"] > results["coassignment_archer_ballista_mean"] + 0.3
    assert results["partition_mode_frequency"] >= 0.3
    assert "ballista5" in results["partition_mode"].split(" | ")
    # One short chain: the diagnostics are computed (ESS positive, R-hat finite), not tight.
    assert results["ess_log_expected_return"] > 2.0
    assert math.isfinite(results["rhat_log_expected_return"])
    # Map 4: the transferred roles play near the expert before any map-4 battle; the fixed
    # structures, started from θ = 0, stay near the random policy.
    assert results["map4_expert_return"] > 15.0
    assert results["map4_random_return"] < 0.0
    assert results["transfer_first_return"] > 0.7 * results["map4_expert_return"]
    baselines = max(results["single_final_return"], results["independent_final_return"])
    assert baselines < 2.0
    assert results["single_final_win_rate"] <= 0.2
    assert results["independent_final_win_rate"] <= 0.2
    assert results["transfer_final_return"] > baselines + 5.0
