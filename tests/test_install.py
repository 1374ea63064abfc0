"""The installed stack: PyTensor links OpenBLAS, torch is the CPU build, versions in range."""

from __future__ import annotations

import subprocess
import sys

import pytensor
import torch


def test_pytensor_blas_flag_in_effect() -> None:
    assert "-lopenblas" in pytensor.config.blas__ldflags


def test_importing_pymc_does_not_warn_about_blas() -> None:
    result = subprocess.run(
        [sys.executable, "-W", "always", "-c", "import pymc, pytensor.tensor.blas"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "could not link to a BLAS" not in result.stderr, result.stderr


def test_pytensor_gemm_uses_blas() -> None:
    """A compiled matrix product runs through the C BLAS Gemm/Dot op, not the numpy fallback."""
    x, y = pytensor.tensor.matrix("x"), pytensor.tensor.matrix("y")
    fn = pytensor.function([x, y], x @ y)
    ops = {type(node.op).__name__ for node in fn.maker.fgraph.toposort()}
    assert ops & {"CGemv", "CGer", "Dot22", "Gemm", "Dot22Scalar"}, ops


def test_torch_is_the_cpu_build() -> None:
    assert torch.version.cuda is None


def test_library_versions_in_supported_ranges() -> None:
    import arviz
    import gymnasium
    import pymc

    assert pymc.__version__.startswith("5.")
    assert arviz.__version__.startswith("0.2")
    assert int(gymnasium.__version__.split(".")[0]) >= 1
