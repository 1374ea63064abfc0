"""Fill PyTensor's compile cache with the C modules of the PyMC models, once, at install.

The first PyMC fit of a model compiles its log density and gradient to C, which takes tens
of seconds per model on two cores (the chapter-3 mixture and the chapter-4 role model:
about 100 s of a cold `make demo` on a quiet machine); PyTensor caches the modules on disk,
so every later process starts warm. This runs one tiny cell of each PyMC family with the
demo's model-defining settings (sizes and sampler) and short loops, in a temporary directory
that is then deleted: no results are kept. The preference family's sampler is compiled by
numba and is cheap; the BO families use torch and compile nothing.

Usage: ``python scripts/precompile.py`` (``make install`` runs it).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
import time
from pathlib import Path

from bayesrl.experiments.cli import _run
from bayesrl.experiments.demo import DEMO_RUNS
from bayesrl.inference.sampling import quiet_pymc

#: Per family: the demo's algorithm that fits the PyMC model, and settings that shorten its
#: loops (the sizes, and so the compiled graphs, stay the demo's). The role model's run is
#: already short at the demo's settings; shortening its MCMC makes it slower, not faster.
SHORTER: dict[str, tuple[str, dict[str, int]]] = {
    "mtrl": ("hb-mtrl", {"train_tasks": 2, "test_tasks": 1, "episodes": 1}),
    "roles": ("bps", {}),
}


def main() -> None:
    start = time.perf_counter()
    args = argparse.Namespace(
        backend="local", workers=1, address=None, quiet=True, memory_budget=None
    )
    with tempfile.TemporaryDirectory(prefix="bayesrl-precompile-") as tmp, quiet_pymc():
        for run in DEMO_RUNS:
            if run.experiment not in SHORTER:
                continue
            algorithm, shorter = SHORTER[run.experiment]
            t0 = time.perf_counter()
            settings = {**run.settings, **shorter}
            with contextlib.redirect_stderr(io.StringIO()):  # the runner's log lines
                _run(run.experiment, [algorithm], 1, 0, settings, Path(tmp) / run.experiment, args)
            print(f"precompiled {run.experiment} ({algorithm}) in {time.perf_counter() - t0:.0f} s")
    print(f"PyTensor's compile cache is warm ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
