"""bayesrl: Bayesian reinforcement learning with transfer (Wilson 2012) on PyMC and BoTorch."""

from __future__ import annotations

import warnings
from importlib.metadata import PackageNotFoundError, version

# ArviZ announces its coming refactor with a FutureWarning on the first import of each day;
# PyMC imports ArviZ, so without this every CLI call and notebook could open with it.
warnings.filterwarnings(
    "ignore", message=r"\s*ArviZ is undergoing a major refactor", category=FutureWarning
)

from bayesrl.envs import make_core, register_envs  # noqa: E402 - after the filter above

try:
    __version__ = version("bayesrl")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"

register_envs()

__all__ = ["__version__", "make_core", "register_envs"]
