"""The shared helpers: the integer validator every layer uses, and atomic writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bayesrl.errors import ConfigError
from bayesrl.utils import atomic_path, atomic_write, check_integer, check_positive_int


@pytest.mark.parametrize("bad", [True, False, 0, -3, 2.0, "3", None])
def test_positive_int_rejects_booleans_floats_and_non_positive(bad: object) -> None:
    with pytest.raises(ValueError, match=r"^n must be a positive integer, got "):
        check_positive_int("n", bad)


def test_integer_checks_convert_numpy_integers_and_raise_the_error_asked_for() -> None:
    value = check_positive_int("n", np.int64(4))
    assert value == 4 and type(value) is int
    assert check_integer("k", 0) == 0
    with pytest.raises(ConfigError, match="k must be an integer >= 2, got 1"):
        check_integer("k", 1, minimum=2, error=ConfigError)
    with pytest.raises(ValueError, match="k must be a non-negative integer, got -1"):
        check_integer("k", -1)


def test_atomic_write_replaces_the_whole_file(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "cell.json"
    atomic_write(target, b"old")
    atomic_write(target, b"new contents")
    assert target.read_bytes() == b"new contents"
    assert [p.name for p in target.parent.iterdir()] == ["cell.json"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "report.html"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half a rep")
        raise RuntimeError("killed mid-write")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html"]
