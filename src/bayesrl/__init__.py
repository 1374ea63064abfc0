"""bayesrl: Bayesian reinforcement learning with transfer (Wilson 2012) on PyMC and BoTorch."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from bayesrl.envs import make_core, register_envs

try:
    __version__ = version("bayesrl")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"

register_envs()

__all__ = ["__version__", "make_core", "register_envs"]
