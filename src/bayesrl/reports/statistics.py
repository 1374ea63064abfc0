"""Across-run statistics the RL community accepts: the interquartile mean (IQM) and its
stratified-bootstrap 95% interval (Agarwal et al. 2021, "Deep RL at the edge of the
statistical precipice"; the ``rliable`` library).

``rliable`` itself is not a dependency: it pins ``arch < 8``, and arch 7.x fails at import
under the pandas 3 this project runs (``deprecate_kwarg() missing 1 required positional
argument``); arch 8+ is outside rliable's pin. The two functions it would give us are short
and are written here the way rliable computes them (docs/decisions.md):

- the IQM is ``scipy.stats.trim_mean(scores, 0.25)`` over all (run, task) scores, the mean of
  the middle 50 % (rliable's ``metrics.aggregate_iqm``);
- the interval is the percentile interval of the IQM over ``reps`` stratified bootstrap
  resamples: within each task (stratum, a column of ``scores``) the runs are drawn with
  replacement (rliable's ``StratifiedBootstrap``, ``method="percentile"``).

Support. Every resample's IQM is an average of observed scores, so a percentile interval
lies inside the observed range [min, max] by construction; it is clipped to that range (and
to a declared ``support`` when the caller knows one, e.g. returns bounded in [0, 2000])
against floating-point round-off, so an interval never leaves the data's support. The
resamples come from a fixed seed: identical scores give identical intervals.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from scipy import stats

from bayesrl.utils import FloatArray

#: Bootstrap resamples per interval (rliable's examples use 2000 to 50 000).
BOOTSTRAP_REPS = 2000
#: Seed of the bootstrap resamples: the same scores always give the same interval.
BOOTSTRAP_SEED = 20210816
#: How ``summary.json`` names the interval it reports.
INTERVAL_METHOD = "IQM, stratified-bootstrap 95% percentile interval (Agarwal et al. 2021)"


def _scores(values: Sequence[float] | FloatArray) -> FloatArray:
    """``values`` as a ``runs x tasks`` float array (a 1-d array is one task)."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"scores must be a non-empty runs x tasks array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("scores must be finite")
    return arr


def iqm(values: Sequence[float] | FloatArray) -> float:
    """Interquartile mean of all scores: the mean of the middle 50 % (25 % cut each side).

    For n scores, ``trim_mean`` drops ⌊0.25 n⌋ from each end, so n < 4 gives the mean.
    """
    return float(stats.trim_mean(_scores(values).ravel(), 0.25))


def stratified_bootstrap_interval(
    values: Sequence[float] | FloatArray,
    level: float = 0.95,
    reps: int = BOOTSTRAP_REPS,
    support: tuple[float, float] | None = None,
    seed: int = BOOTSTRAP_SEED,
    statistic: Literal["iqm", "median"] = "iqm",
) -> tuple[float, float]:
    """Percentile ``level`` interval of the IQM (or median) over stratified bootstrap
    resamples.

    Args:
        values: ``runs`` scores, or ``runs x tasks`` (runs resampled within each task).
        level: coverage of the interval, in (0, 1).
        reps: bootstrap resamples.
        support: ``(low, high)`` the scores cannot leave, when known; the interval is
            clipped to it as well as to the observed range.
        seed: seed of the resampling.
        statistic: ``"iqm"``, or ``"median"`` (for censored scores such as episodes until a
            threshold, where "never" is a large value).

    Returns:
        ``(low, high)``; a single run gives the point ``(x, x)``.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level!r}")
    if reps < 1:
        raise ValueError(f"reps must be a positive integer, got {reps!r}")
    scores = _scores(values)
    runs, tasks = scores.shape
    rng = np.random.default_rng(seed)
    index = rng.integers(runs, size=(reps, runs, tasks))
    resampled = np.take_along_axis(scores[None], index, axis=1).reshape(reps, -1)
    if statistic == "iqm":
        estimates = stats.trim_mean(resampled, 0.25, axis=1)
    elif statistic == "median":
        estimates = np.median(resampled, axis=1)
    else:
        raise ValueError(f"statistic must be 'iqm' or 'median', got {statistic!r}")
    alpha = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(estimates, [alpha, 100.0 - alpha])
    floor, ceiling = float(scores.min()), float(scores.max())
    if support is not None:
        floor, ceiling = max(floor, support[0]), min(ceiling, support[1])
    return float(np.clip(low, floor, ceiling)), float(np.clip(high, floor, ceiling))


def point_statistics(
    values: Sequence[float] | FloatArray, support: tuple[float, float] | None = None
) -> dict[str, Any]:
    """One curve point across runs: ``n``, ``mean``, ``iqm`` and the IQM's interval
    (``ci95_low``, ``ci95_high``)."""
    scores = _scores(values)
    low, high = stratified_bootstrap_interval(scores, support=support)
    return {
        "n": int(scores.shape[0]),
        "mean": float(scores.mean()),
        "iqm": iqm(scores),
        "ci95_low": low,
        "ci95_high": high,
    }
