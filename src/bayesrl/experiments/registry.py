"""Finds the experiments and the thesis figures they reproduce.

Every module of :mod:`bayesrl.experiments` that defines ``EXPERIMENT`` is an experiment;
its ``FIGURES`` (if any) are the figures ``bayesrl reproduce`` knows. Figures of the thesis
whose experiment does not exist yet are listed in :data:`PLANNED_FIGURES`, so ``list`` and
``reproduce`` can say so instead of pretending.
"""

from __future__ import annotations

import importlib
import pkgutil
from functools import cache

from bayesrl.errors import ConfigError
from bayesrl.experiments.base import Experiment, Figure

#: Thesis figures still waiting for their experiment: id -> what is missing.
PLANNED_FIGURES: dict[str, str] = {}


@cache
def _discover() -> tuple[dict[str, Experiment], dict[str, Figure]]:
    import bayesrl.experiments as package

    experiments: dict[str, Experiment] = {}
    figures: dict[str, Figure] = {}
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{package.__name__}.{info.name}")
        experiment = getattr(module, "EXPERIMENT", None)
        if isinstance(experiment, Experiment):
            experiments[experiment.name] = experiment
            figures.update({f.id: f for f in getattr(module, "FIGURES", ())})
    return experiments, figures


def experiments() -> dict[str, Experiment]:
    """All experiments by name."""
    return _discover()[0]


def figures() -> dict[str, Figure]:
    """All reproducible thesis figures by id."""
    return _discover()[1]


def get_experiment(name: str) -> Experiment:
    found = experiments()
    if name not in found:
        raise ConfigError(f"unknown experiment {name!r}; expected one of {', '.join(found)}")
    return found[name]


def get_figure(figure_id: str) -> Figure:
    found = figures()
    if figure_id in found:
        return found[figure_id]
    if figure_id in PLANNED_FIGURES:
        raise ConfigError(
            f"figure {figure_id!r} cannot be reproduced yet: {PLANNED_FIGURES[figure_id]}"
        )
    known = sorted(found) + sorted(set(PLANNED_FIGURES) - set(found))
    raise ConfigError(f"unknown figure {figure_id!r}; expected one of {', '.join(known)}")
