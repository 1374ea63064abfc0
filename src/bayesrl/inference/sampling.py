"""Helpers shared by the PyMC-backed fits of :mod:`bayesrl.inference`."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def quiet_pymc() -> Iterator[None]:
    """Silence PyMC's per-call INFO/WARNING lines (one fit per query or per policy-search
    iteration would flood the logs). The convergence facts they report are kept by the
    callers' diagnostics instead."""
    logger = logging.getLogger("pymc")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)
