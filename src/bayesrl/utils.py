"""Small helpers every layer shares: the array aliases, argument checks, atomic writes and
the memory budget of big allocations.

The checks return the value converted (``int`` or ``float``) or raise ``ValueError`` naming
the argument, the bad value and what was expected. Booleans are rejected everywhere a number
is expected: ``True`` is an ``int`` to Python, never a count or a scale to us.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
import threading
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
        # mkstemp creates the file 0600; the finished file gets what open() would give it,
        # 0666 less the umask, like every other file the user creates.
        os.chmod(tmp, 0o666 & ~current_umask())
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


# -- JSON with non-finite floats ---------------------------------------------------------
#: How non-finite floats are written in our JSON files (JSON has no inf or NaN).
NONFINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}


def encode_json(value: Any) -> Any:
    """``value`` ready for strict JSON: non-finite floats as the strings ``"inf"``, ``"-inf"``,
    ``"nan"`` (decoded by :func:`decode_json`), numpy scalars and arrays as Python, tuples as
    lists, mapping keys as strings.

    >>> encode_json({"t": float("inf"), "x": (1.0, float("nan"))})
    {'t': 'inf', 'x': [1.0, 'nan']}
    """
    if isinstance(value, dict) or hasattr(value, "items"):
        return {str(k): encode_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [encode_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return encode_json(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def decode_json(value: Any) -> Any:
    """The inverse of :func:`encode_json` on numbers: the strings ``"inf"``, ``"-inf"`` and
    ``"nan"`` become floats again, recursively (for files where no text field can hold
    those words: results summaries and cells).

    >>> decode_json({"t": "inf", "x": [1.0, "nan"], "env": "arm"})
    {'t': inf, 'x': [1.0, nan], 'env': 'arm'}
    """
    if isinstance(value, dict):
        return {k: decode_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [decode_json(v) for v in value]
    if isinstance(value, str) and value in NONFINITE:
        return NONFINITE[value]
    return value


def dumps_json(value: Any, indent: int | None = 2) -> str:
    """Strict JSON text of ``value`` after :func:`encode_json` (sorted keys when compact)."""
    if indent is None:
        return json.dumps(
            encode_json(value), sort_keys=True, separators=(",", ":"), allow_nan=False
        )
    return json.dumps(encode_json(value), indent=indent, allow_nan=False)


def read_json(path: Path, error: type[Exception] = ValueError, decode: bool = False) -> Any:
    """The JSON content of ``path``, or ``error`` naming the file and what is wrong with it.

    Args:
        path: the file.
        error: raised for a missing, unreadable, empty or invalid file (the message names
            ``path``); callers pass their layer's error.
        decode: apply :func:`decode_json` (non-finite floats back from their strings).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except IsADirectoryError:
        raise error(f"{path} is a directory, expected a JSON file") from None
    except UnicodeDecodeError:
        raise error(f"{path} is damaged: not UTF-8 text") from None
    except OSError as err:
        raise error(f"cannot read {path}: {err.strerror or err}") from None
    if not text.strip():
        raise error(f"{path} is damaged: the file is empty") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise error(
            f"{path} is damaged: invalid JSON at line {err.lineno} column {err.colno} ({err.msg})"
        ) from None
    return decode_json(data) if decode else data


_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask (read by setting and restoring it, under a lock)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


# -- memory budget -----------------------------------------------------------------------
#: Default budget: this fraction of the machine's physical memory.
MEMORY_FRACTION = 0.5
#: Environment variable overriding the budget (bytes, or a size such as ``8G``, ``512M``).
MEMORY_BUDGET_ENV = "BAYESRL_MEMORY_BUDGET"
_SIZE = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*([kmgt]?)i?b?\s*$", re.IGNORECASE)
_UNITS = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}
_budget_override: int | None = None


def parse_bytes(name: str, text: str) -> int:
    """``"8G"``, ``"512M"``, ``"1.5g"``, ``"1000000"`` as a positive number of bytes.

    >>> parse_bytes("budget", "2G")
    2147483648
    >>> parse_bytes("budget", "lots")
    Traceback (most recent call last):
    ...
    ValueError: budget must be a size such as 8G, 512M or a number of bytes, got 'lots'
    """
    match = _SIZE.match(str(text))
    value = float(match.group(1)) * _UNITS[match.group(2).lower()] if match else 0.0
    if not match or not value >= 1:
        raise ValueError(
            f"{name} must be a size such as 8G, 512M or a number of bytes, got {text!r}"
        )
    return int(value)


def format_bytes(n: float) -> str:
    """``n`` bytes in the largest binary unit below it, one decimal: ``'21.9 GiB'``."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


def physical_memory() -> int:
    """The machine's physical memory in bytes (``sysconf``; ``/proc/meminfo`` as fallback)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) * 1024
        raise


def memory_budget() -> int:
    """Bytes one computation (one experiment cell) may allocate in its big arrays.

    In order: the value set by :func:`use_memory_budget`, the environment variable
    ``BAYESRL_MEMORY_BUDGET`` (a size such as ``8G``), or :data:`MEMORY_FRACTION` of the
    machine's physical memory.
    """
    if _budget_override is not None:
        return _budget_override
    text = os.environ.get(MEMORY_BUDGET_ENV)
    if text:
        return parse_bytes(MEMORY_BUDGET_ENV, text)
    return int(MEMORY_FRACTION * physical_memory())


@contextmanager
def use_memory_budget(budget: int | None) -> Iterator[None]:
    """Within the block, :func:`memory_budget` is ``budget`` (None: leave it as it is)."""
    global _budget_override
    previous = _budget_override
    if budget is not None:
        _budget_override = check_positive_int("memory budget", budget)
    try:
        yield
    finally:
        _budget_override = previous


def check_memory(
    what: str,
    parts: dict[str, float],
    advice: str,
    error: type[Exception] = MemoryError,
    budget: int | None = None,
) -> int:
    """Refuse an allocation whose estimate exceeds the memory budget, before making it.

    Args:
        what: the computation, e.g. ``"lspi on the PlanarArmCore"``.
        parts: estimated bytes of its big arrays, by name; their sum is the estimate.
        advice: the settings that lower it, named as the user sets them.
        error: the exception raised (callers pass their layer's configuration error).
        budget: bytes allowed; default :func:`memory_budget`.

    Returns:
        The estimate in bytes, when it fits.

    >>> check_memory("x", {"A": 2.0**31}, "lower n", budget=2**30)
    Traceback (most recent call last):
    ...
    MemoryError: x would need about 2.0 GiB (A 2.0 GiB), over the memory budget of 1.0 GiB; \
lower n, or raise the budget (--memory-budget or BAYESRL_MEMORY_BUDGET)
    """
    total = int(sum(parts.values()))
    limit = memory_budget() if budget is None else budget
    if total > limit:
        detail = ", ".join(
            f"{name} {format_bytes(size)}"
            for name, size in sorted(parts.items(), key=lambda kv: -kv[1])
            if size >= 0.01 * total
        )
        raise error(
            f"{what} would need about {format_bytes(total)} ({detail}), over the memory budget "
            f"of {format_bytes(limit)}; {advice}, or raise the budget (--memory-budget or "
            f"{MEMORY_BUDGET_ENV})"
        )
    return total


__all__ = [
    "FloatArray",
    "IntArray",
    "atomic_path",
    "atomic_write",
    "check_choice",
    "check_integer",
    "check_memory",
    "check_nonnegative",
    "check_positive",
    "check_positive_int",
    "current_umask",
    "decode_json",
    "dumps_json",
    "encode_json",
    "format_bytes",
    "memory_budget",
    "parse_bytes",
    "physical_memory",
    "read_json",
    "use_memory_budget",
]
