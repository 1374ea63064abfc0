"""Make every interpreter of this virtual environment start with PyTensor's BLAS flag.

Writes ``bayesrl_pytensor_flags.pth`` into the environment's site-packages. Python runs a
``.pth`` line that starts with ``import`` at start-up, before any user code, so scripts,
``pytest`` and Jupyter kernels of the venv all link OpenBLAS. Our flag goes first in
``PYTENSOR_FLAGS``, so a flag the user sets there still wins.

Usage: ``python scripts/write_pytensor_flags.py blas__ldflags=-lopenblas``
"""

import sys
import sysconfig
from pathlib import Path

flags = sys.argv[1]
# Prepended once: a child process inherits the variable and must not grow it again.
line = (
    f"import os; _f = os.environ.get('PYTENSOR_FLAGS', ''); "
    f"os.environ['PYTENSOR_FLAGS'] = _f if {flags!r} in _f "
    f"else ','.join(x for x in ({flags!r}, _f) if x)\n"
)
target = Path(sysconfig.get_paths()["purelib"]) / "bayesrl_pytensor_flags.pth"
target.write_text(line)
print(f"wrote {target}")
