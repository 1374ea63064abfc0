"""Small helpers every layer shares: the array aliases, argument checks, atomic writes.

The checks return the value converted (``int`` or ``float``) or raise ``ValueError`` naming
the argument, the bad value and what was expected. Booleans are rejected everywhere a number
is expected: ``True`` is an ``int`` to Python, never a count or a scale to us.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def check_integer(
    name: str, value: Any, minimum: int = 0, error: type[ValueError] = ValueError
) -> int:
    """Return ``value`` as an int if it is an integer ≥ ``minimum``, else raise ``error``.

    >>> check_integer("n", 0)
    0
    >>> check_integer("truncation", 1, minimum=2)
    Traceback (most recent call last):
    ...
    ValueError: truncation must be an integer >= 2, got 1
    """
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        what = {0: "a non-negative integer", 1: "a positive integer"}.get(
            minimum, f"an integer >= {minimum}"
        )
        raise error(f"{name} must be {what}, got {value!r}")
    return int(value)


def check_positive_int(name: str, value: Any, error: type[ValueError] = ValueError) -> int:
    """Return ``value`` as an int, or raise ``error`` (``ValueError``) naming ``name``.

    >>> check_positive_int("n", 3)
    3
    >>> check_positive_int("n", True)
    Traceback (most recent call last):
    ...
    ValueError: n must be a positive integer, got True
    """
    return check_integer(name, value, 1, error)


def check_positive(name: str, value: Any) -> float:
    """Return ``value`` as a float, or raise ``ValueError`` unless it is finite and > 0."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def check_nonnegative(name: str, value: Any) -> float:
    """Return ``value`` as a float, or raise ``ValueError`` unless it is finite and >= 0."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise ValueError(f"{name} must be a non-negative number, got {value!r}")
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
    return float(value)


def check_choice(name: str, value: Any, allowed: tuple[str, ...]) -> str:
    """Return ``value`` if it is one of ``allowed``, else raise ``ValueError`` listing them."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return str(value)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` that replaces ``path`` when the block succeeds.

    Whatever writes to the yielded path (``to_netcdf``, ``savefig``, plain writes), readers
    of ``path`` see the old file or the whole new one, never a partial one; on an exception
    the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


__all__ = [
    "FloatArray",
    "IntArray",
    "atomic_path",
    "atomic_write",
    "check_choice",
    "check_integer",
    "check_nonnegative",
    "check_positive",
    "check_positive_int",
]
