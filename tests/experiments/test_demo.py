"""The demo's runs: one per experiment family, valid, and no bigger than the quick figures.

The demo itself takes minutes (its wall time is in docs/decisions.md); these checks keep its
configs what they claim to be without running it.
"""

from __future__ import annotations

from numbers import Real

from bayesrl.experiments import registry
from bayesrl.experiments.base import apply_settings
from bayesrl.experiments.demo import DEMO_RUNS


def test_every_experiment_family_has_one_demo_run() -> None:
    names = [run.experiment for run in DEMO_RUNS]
    assert sorted(names) == sorted(registry.experiments())
    assert len(set(names)) == len(names)
    assert len({run.directory for run in DEMO_RUNS}) == len(DEMO_RUNS)


def test_demo_settings_and_algorithms_are_valid() -> None:
    for run in DEMO_RUNS:
        experiment = registry.get_experiment(run.experiment)
        config = apply_settings(experiment.default_config(), dict(run.settings))
        assert experiment.check_algorithms(list(run.algorithms)) == list(run.algorithms)
        for key, value in run.settings.items():
            assert getattr(config, key) == value, (run.experiment, key)


def test_demo_budgets_are_at_most_the_quick_figures() -> None:
    """Every budget key the demo sets is no larger than in any ``--quick`` figure of its
    experiment (on the same environment, where the figure names one), with one run per
    algorithm: the demo is the smallest thing we ship."""
    for run in DEMO_RUNS:
        assert run.runs == 1
        env = run.settings.get("env")
        quick = [
            f.quick_settings
            for f in registry.figures().values()
            if f.experiment == run.experiment and f.settings.get("env", env) == env
        ]
        assert quick, run.experiment
        compared = 0
        for key, value in run.settings.items():
            bounds = [q[key] for q in quick if isinstance(q.get(key), Real)]
            if bounds and isinstance(value, Real) and not isinstance(value, bool):
                assert value <= min(bounds), (run.experiment, key, value, bounds)
                compared += 1
        assert compared >= 1, run.experiment  # at least the episode or query budget
