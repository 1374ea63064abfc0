"""Shared fixtures."""

from __future__ import annotations

import numpy as np
import pytest

import bayesrl  # noqa: F401  (registers the environments)
from bayesrl.envs import ENVIRONMENTS
from bayesrl.envs.battle import BattleCore

ENV_IDS = sorted(ENVIRONMENTS)
#: The single-agent domains. The tactical battle (ch. 4) is a team under central control with
#: one observation block per unit; tile-coding baselines cannot grid it, and its baselines
#: are the ``roles`` experiment's.
SINGLE_AGENT_ENV_IDS = [e for e in ENV_IDS if not issubclass(ENVIRONMENTS[e][1], BattleCore)]


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20121214)


#: Test files holding the longest single tests (``pytest --durations=40``, two workers on a
#: quiet machine: the ch. 6 notebook 111 s, the runner's kill and backend tests 23–51 s, the
#: ch. 4 notebook 51 s). They are collected first, keeping their own order, so that xdist
#: starts them early and its workers end together, rather than one worker running a
#: two-minute notebook alone at the end of the suite (longest-first scheduling).
LONG_FIRST = (
    "tests/test_notebook_ch6.py",
    "tests/test_notebook_ch4.py",
    "tests/experiments/test_runner.py",
    "tests/inference/test_mdp_mixture.py",
    "tests/test_notebooks.py",
    "tests/test_notebook_ch3.py",
    "tests/inference/test_role_prior.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {path: i for i, path in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))
