"""Execute every notebook in ``notebooks/`` at its SMOKE_TEST settings and check its numbers.

Each notebook runs top to bottom in a kernel on this interpreter (``sys.executable``) with
``SMOKE_TEST=1``. A final cell is appended that prints the notebook's ``results`` dict as JSON.
The chapter-5 notebook's numbers are then checked against thresholds measured at those
settings, with margin.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpec, KernelSpecManager
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
RESULTS_MARKER = "__NOTEBOOK_RESULTS__"
CELL_TIMEOUT = 120  # seconds per cell


class _CurrentInterpreter(KernelSpecManager):
    """Resolves every kernel name to an ipykernel on the running interpreter."""

    def get_kernel_spec(self, kernel_name: str) -> KernelSpec:
        return KernelSpec(
            argv=[sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            display_name=f"Python ({sys.executable})",
            language="python",
        )


def run_notebook(path: Path) -> dict[str, Any]:
    """Execute ``path`` with SMOKE_TEST=1; return its ``results`` dict (or {} if none)."""
    nb = nbformat.read(path, as_version=4)
    nb.cells.append(
        nbformat.v4.new_code_cell(
            "import json\n"
            "if 'results' in globals():\n"
            f"    print({RESULTS_MARKER!r} + json.dumps(results))"
        )
    )
    client = NotebookClient(
        nb,
        timeout=CELL_TIMEOUT,
        km=KernelManager(kernel_spec_manager=_CurrentInterpreter()),
        resources={"metadata": {"path": str(path.parent)}},
    )
    previous = os.environ.get("SMOKE_TEST")
    os.environ["SMOKE_TEST"] = "1"  # inherited by the kernel process
    try:
        client.execute()
    finally:
        if previous is None:
            del os.environ["SMOKE_TEST"]
        else:
            os.environ["SMOKE_TEST"] = previous
    for output in nb.cells[-1].outputs:
        for line in output.get("text", "").splitlines():
            if line.startswith(RESULTS_MARKER):
                return json.loads(line.removeprefix(RESULTS_MARKER))
    return {}


def check_ch5(results: dict[str, Any]) -> None:
    """Numbers measured at the smoke settings (cap 200 steps, 10 episodes, SEED 2012).

    A balancing policy earns about 1200 (200 steps and the 1000 bonus), a dropped pole a few
    tens. Measured (with the return GP's output-scale prior): MBOA's incumbent 1199.5 on its
    one episode, 786 on five fresh ones (it drops the pole from some start states; BOA's
    incumbent: 992); BOA's GP at its incumbent 1202.1 ± 45.7 against 1199.6 observed; fitted
    β 0.207, MBOA's last β 0.980.

    Bounds are the measured value ± 3 Monte Carlo standard deviations, measured by rerunning
    the notebook with SEED 2013-2021 (sd and mean − observed: over the 4 of them whose BOA
    incumbent also balances, as here) and, for β, with the model roll-outs' seed
    (``SEED + 4``) changed to 100-109 and the data kept:

    - posterior sd at the incumbent: 45.6, 47.4, 38.5, 38.7 (sd 4.2 with 45.7) → 45.7 ± 12.7;
    - posterior mean − observed: −0.09, 6.81, −0.45, 0.31 (sd 3.0 with 2.52) → 2.5 ± 9;
    - fitted β over the roll-out seeds: 0.21-0.96, sd 0.24 → 0.207 ± 0.72 (0.24 is also the
      Monte Carlo sd taken for MBOA's last β: 0.980 ± 0.72);
    - MBOA's incumbent estimate over the seeds: 1199.5-1199.9, sd 0.16 → above 1199.0.
    """
    assert results["smoke_test"] is True
    assert 1199.0 < results["mboa_final_estimate"] <= 1200.0
    assert results["mboa_final_evaluated"] > 600.0
    assert results["boa_final_evaluated"] > 600.0
    # The GP follows its data up to the fitted noise: the slice at t = 0 is the incumbent.
    observed = results["boa_observed_best"]
    assert observed > 1000.0
    assert results["slice_posterior_mean_at_incumbent"] - observed == pytest.approx(2.5, abs=9.0)
    assert results["slice_posterior_sd_at_incumbent"] == pytest.approx(45.7, abs=12.7)
    assert results["beta_fitted"] == pytest.approx(0.207, abs=0.72)
    assert results["mboa_beta_last_iteration"] == pytest.approx(0.980, abs=0.72)


CHECKS = {"ch5_bayesian_optimisation.ipynb": check_ch5}


def dedicated_test(path: Path) -> Path:
    """``tests/test_notebook_<chapter>.py``: a notebook's own test module, if it has one.

    A notebook whose chapter has such a module (``ch3_...ipynb`` -> ``test_notebook_ch3.py``)
    is executed and checked there, with :func:`run_notebook`, and not collected here.
    """
    return Path(__file__).with_name(f"test_notebook_{path.stem.split('_')[0]}.py")


@pytest.mark.parametrize(
    "path",
    [p for p in sorted(NOTEBOOKS.glob("*.ipynb")) if not dedicated_test(p).exists()],
    ids=lambda p: p.name,
)
def test_notebook_executes(path: Path) -> None:
    results = run_notebook(path)
    check = CHECKS.get(path.name)
    if check is not None:
        check(results)
