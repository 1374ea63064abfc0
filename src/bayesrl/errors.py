"""The exceptions that every layer of the library may raise and the command line reports.

The command line exits 2 with the one-line message of a :class:`ConfigError` (bad input,
nothing computed) and 1 with that of a :class:`CellsFailed` (the input was fine, some cells
failed while computing; the finished ones are kept).
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A bad configuration key or value; the message names the key and what is allowed."""


class MemoryBudgetError(ConfigError):
    """An allocation whose estimate exceeds the memory budget; the message names the setting
    that lowers it."""


class ResultsLocked(ConfigError):
    """Another process holds the lock of a results directory; the message names it."""


class DamagedFileError(ConfigError):
    """A file of a results directory cannot be read back; the message names the file."""


class CellsFailed(RuntimeError):
    """Some cells of a run raised; the finished cells were stored.

    Attributes:
        failures: ``(cell label, one-line error)`` per failed cell.
    """

    def __init__(self, failures: list[tuple[str, str]], log: str | None = None) -> None:
        self.failures = failures
        self.log = log
        names = ", ".join(label for label, _ in failures)
        first = failures[0][1] if failures else ""
        where = f"; tracebacks in {log}" if log else ""
        super().__init__(
            f"{len(failures)} cell{'s' if len(failures) != 1 else ''} failed ({names}): "
            f"first error: {first}{where}"
        )


class ResultsWarning(UserWarning):
    """A results directory holds a file that is not counted (damaged, duplicated, or
    computed under another config); the message names the file and where it went."""


__all__ = [
    "CellsFailed",
    "ConfigError",
    "DamagedFileError",
    "MemoryBudgetError",
    "ResultsLocked",
    "ResultsWarning",
]
