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
line = (
    "import os; os.environ['PYTENSOR_FLAGS'] = ','.join("
    f"f for f in ({flags!r}, os.environ.get('PYTENSOR_FLAGS', '')) if f)\n"
)
target = Path(sysconfig.get_paths()["purelib"]) / "bayesrl_pytensor_flags.pth"
target.write_text(line)
print(f"wrote {target}")
