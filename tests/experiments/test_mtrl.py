"""The ``mtrl`` experiment: config keys, tiny runs of every algorithm, figures registered."""

from __future__ import annotations

import numpy as np
import pytest

from bayesrl.errors import ConfigError
from bayesrl.experiments.base import apply_settings
from bayesrl.experiments.mtrl import EXPERIMENT, FIGURES, MTRLConfig, run_cell
from bayesrl.experiments.registry import get_figure

TINY = {
    "size": 6,
    "n_colors": 2,
    "n_classes": 2,
    "train_tasks": 3,
    "test_tasks": 2,
    "episodes": 2,
    "draws": 40,
    "tune": 40,
    "truncation": 4,
}


def test_issue_keys_exist() -> None:
    names = {f for f in MTRLConfig.__dataclass_fields__}
    assert {
        "domain",
        "size",
        "n_colors",
        "n_classes",
        "train_tasks",
        "test_tasks",
        "k",
        "sigma",
        "alpha_prior",
        "aux_classes",
        "episodes",
        "max_steps",
    } <= names


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("domain", "3", "domain"),
        ("alpha_prior", "1", "alpha_prior"),
        ("alpha_prior", "1,-2", "alpha_prior"),
        ("truncation", "1", "truncation"),
        ("train_tasks", "-1", "train_tasks"),
        ("curve", "steps", "curve"),
    ],
)
def test_bad_settings(key: str, value: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        apply_settings(MTRLConfig(), {key: value})


def test_episodes_curve_of_every_algorithm() -> None:
    config = apply_settings(MTRLConfig(), TINY)
    results = {a: run_cell(config, a, np.random.default_rng(0)) for a in EXPERIMENT.algorithms}
    for result in results.values():
        assert [x for x, _ in result.rows] == [1.0, 2.0]
        assert all(v < 0 for _, v in result.rows)  # costs
        assert result.metrics["n_classes"] == 2.0
        assert 1 <= result.metrics["classes_in_training"] <= 2
    assert results["uninformed"].metrics["classes_found"] is None
    assert results["pooled"].metrics["classes_found"] == 1.0
    found = results["hb-mtrl"].metrics["classes_found"]
    assert found is not None and 1 <= found <= 3
    assert "hierarchy" in results["hb-mtrl"].posteriors
    # Common random numbers: the same test tasks, so the same optimum for every algorithm.
    optima = {r.metrics["optimal_return"] for r in results.values()}
    assert len(optima) == 1


def test_training_tasks_curve_and_the_uninformed_line() -> None:
    config = apply_settings(
        MTRLConfig(), {**TINY, "domain": "2", "curve": "training-tasks", "eval_every": "1"}
    )
    uninformed = run_cell(config, "uninformed", np.random.default_rng(1))
    pooled = run_cell(config, "pooled", np.random.default_rng(1))
    assert [x for x, _ in uninformed.rows] == [0.0, 1.0, 2.0, 3.0]
    assert len({v for _, v in uninformed.rows}) == 1  # the horizontal line
    # Before any training task the pooled agent is the uninformed one (same randomness).
    assert pooled.rows[0] == uninformed.rows[0]
    again = run_cell(config, "pooled", np.random.default_rng(1))
    assert again.rows == pooled.rows


def test_figures() -> None:
    assert [f.id for f in FIGURES] == ["fig3.4", "fig3.5", "fig3.6"]
    for fig in FIGURES:
        assert get_figure(fig.id) is fig
        config = apply_settings(MTRLConfig(), {**fig.settings, **fig.quick_settings})
        assert config.n_classes == 4 and config.n_colors == 8
    assert get_figure("fig3.6").settings["size"] == 30


def test_class_params_reaches_the_hierarchy(monkeypatch: pytest.MonkeyPatch) -> None:
    from bayesrl.inference.mdp_mixture import Hierarchy

    seen: list[tuple[str, bool]] = []
    original = Hierarchy.from_draw.__func__  # type: ignore[attr-defined]

    def spy(  # type: ignore[no-untyped-def]
        cls, idata, y, draw, prior, aux=3, new="predictive", class_params="draw", estimate_var=None
    ):
        seen.append((class_params, estimate_var is not None))
        if estimate_var is not None:  # the measurements' variances, one row per task
            assert estimate_var.shape == y.shape and np.all(estimate_var >= 0)
        return original(cls, idata, y, draw, prior, aux, new, class_params, estimate_var)

    monkeypatch.setattr(Hierarchy, "from_draw", classmethod(spy))
    for value, measured in (("predictive", False), ("draw", False), ("draw", True)):
        seen.clear()
        config = apply_settings(
            MTRLConfig(),
            {**TINY, "train_tasks": 1, "class_params": value, "measurement_error": measured},
        )
        run_cell(config, "hb-mtrl", np.random.default_rng(0))
        assert seen == [(value, measured)]
    assert MTRLConfig().class_params == "posterior"  # ours; the thesis figures pin "draw"
    assert all(f.settings["class_params"] == "draw" for f in FIGURES)  # the thesis's plug-in Ψ̂
    assert MTRLConfig().measurement_error is False  # and its estimates taken as exact
    assert EXPERIMENT.added_keys["class_params"] == "draw"  # older results resume as they were
    assert EXPERIMENT.added_keys["measurement_error"] is False
