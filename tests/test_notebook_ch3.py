"""Execute ``notebooks/ch3_multitask_transfer.ipynb`` at SMOKE_TEST settings; check its numbers."""

from __future__ import annotations

import math
from pathlib import Path

from tests.test_notebooks import NOTEBOOKS, run_notebook

NOTEBOOK: Path = NOTEBOOKS / "ch3_multitask_transfer.ipynb"


def test_ch3_notebook() -> None:
    """Measured at the smoke settings (12x12, 4 colours, 3 classes, 15 training tasks, seed
    2012, marginalised NUTS, two chains of 150 draws): 2 classes found (the 2 that occur among
    the training tasks), ARI 1.0; lp R-hat 1.04, ESS 40 (α alone mixes slowly: R-hat 1.24,
    ESS 6); first-episode return −169 (informed) against −561 (uninformed) and −443 (pooled)
    on 8 test tasks."""
    results = run_notebook(NOTEBOOK)
    assert results["smoke_test"] is True
    # Only two of the three classes occur among the 15 training tasks at this seed.
    assert results["classes_found"] == results["true_classes_in_training"] == 2
    assert results["ari"] > 0.9
    assert results["rhat_lp"] < 1.1
    assert results["ess_lp"] > 20
    assert math.isfinite(results["rhat_alpha"]) and results["ess_alpha"] > 0
    # Transfer: the informed agent's first episode costs far less than the uninformed one's.
    assert results["first_episode_hb"] > 0.5 * results["first_episode_uninformed"]
    assert results["first_episode_hb"] > results["first_episode_pooled"]
