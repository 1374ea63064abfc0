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
