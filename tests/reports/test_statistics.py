"""IQM and its stratified-bootstrap interval against hand values and SciPy's bootstrap."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from bayesrl.reports.statistics import iqm, point_statistics, stratified_bootstrap_interval


def test_iqm_by_hand() -> None:
    # 8 scores sorted -50, 1, 2, 3, 4, 5, 6, 100: trim 2 from each end, mean of 2, 3, 4, 5.
    assert iqm([100.0, 1.0, 3.0, 4.0, 5.0, 6.0, -50.0, 2.0]) == pytest.approx(3.5)
    # Fewer than 4 scores: nothing is trimmed.
    assert iqm([1.0, 2.0, 6.0]) == pytest.approx(3.0)


def test_two_bounded_runs_stay_in_the_support() -> None:
    # The case: two returns in [0, 2000]; a t-interval gave [-4543, 7585].
    low, high = stratified_bootstrap_interval([0.0, 1042.0])
    assert 0.0 <= low <= high <= 1042.0
    assert (low, high) == (0.0, 1042.0)  # resamples are {0,0}, {0,1042}, {1042,1042}
    low, high = stratified_bootstrap_interval([10.0, 20.0, 30.0], support=(0.0, 25.0))
    assert high <= 25.0


def test_single_run_is_a_point_and_results_are_deterministic() -> None:
    assert stratified_bootstrap_interval([3.5]) == (3.5, 3.5)
    x = np.random.default_rng(0).normal(size=20)
    assert stratified_bootstrap_interval(x) == stratified_bootstrap_interval(x)


def test_matches_scipy_percentile_bootstrap_of_the_iqm() -> None:
    x = np.random.default_rng(1).gamma(2.0, 3.0, size=30)
    ours = stratified_bootstrap_interval(x, reps=20_000)
    ref = stats.bootstrap(
        (x,),
        lambda s, axis: stats.trim_mean(s, 0.25, axis=axis),
        n_resamples=20_000,
        method="percentile",
        rng=np.random.default_rng(2),
    ).confidence_interval
    assert ours == pytest.approx((ref.low, ref.high), abs=0.03 * np.ptp(x))
    assert ours[0] < iqm(x) < ours[1]


def test_runs_are_resampled_within_each_task() -> None:
    # Task 0 scores are all 0, task 1 all 100: every stratified resample keeps 3 of each, so
    # the IQM of the 6 pooled scores is always 50 and the interval has width 0. An
    # unstratified bootstrap over the 6 pooled scores would not be.
    scores = np.array([[0.0, 100.0]] * 3)
    assert stratified_bootstrap_interval(scores) == (50.0, 50.0)


def test_point_statistics_keeps_the_mean() -> None:
    point = point_statistics([0.0, 0.0, 0.0, 1000.0])
    assert point["n"] == 4
    assert point["mean"] == 250.0
    assert point["iqm"] == 0.0  # trims one from each end: mean of 0, 0
    assert point["ci95_low"] == 0.0 and point["ci95_high"] <= 1000.0


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="non-empty"):
        iqm([])
    with pytest.raises(ValueError, match="finite"):
        iqm([1.0, float("nan")])
    with pytest.raises(ValueError, match="level"):
        stratified_bootstrap_interval([1.0, 2.0], level=1.5)
