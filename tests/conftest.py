"""Shared fixtures."""

from __future__ import annotations

import numpy as np
import pytest

import bayesrl  # noqa: F401  (registers the environments)
from bayesrl.envs import ENVIRONMENTS

ENV_IDS = sorted(ENVIRONMENTS)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20121214)
