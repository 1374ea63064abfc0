"""What the MBOA benches share: one figure cell's search, set up as the runner sets it up.

Not a bench itself (``make bench`` runs ``bench_*.py``); the benches import it from their
own directory.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np


def figure_cell(
    figure: str, algorithm: str, run: int, changes: Mapping[str, Any]
) -> tuple[Any, Any, Any, Any, np.random.Generator]:
    """(config, learner, its settings, problem, learning rng) of ``algorithm``'s cell ``run``
    of ``figure`` (seed 0), with the dotted ``changes`` applied over the figure's settings,
    so that its search draws as the committed cell's does."""
    from bayesrl.experiments import policy_search, registry
    from bayesrl.experiments.base import apply_settings
    from bayesrl.experiments.runner import cell_rng

    config = apply_settings(
        policy_search.PolicySearchConfig(), {**registry.figures()[figure].settings, **changes}
    )
    learner, settings_key = policy_search.LEARNERS[algorithm]
    learn_rng, _ = cell_rng(0, run).spawn(2)  # as run_cell draws it
    problem = policy_search.make_problem(config)
    return config, learner, getattr(config, settings_key), problem, learn_rng


def check_scenarios(names: Iterable[str], known: Mapping[str, Any]) -> None:
    """Exit with the unknown names and the known ones if any of ``names`` is unknown."""
    unknown = [name for name in names if name not in known]
    if unknown:
        raise SystemExit(f"unknown scenarios {unknown}; expected some of {sorted(known)}")
