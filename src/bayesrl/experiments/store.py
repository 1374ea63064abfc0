"""The results directory: one atomic file per finished cell, everything else rebuilt from them.

Layout of ``OUT/``::

    manifest.json            experiment, config and seed the directory belongs to
    cells/<alg>__run<r>.json one per finished (algorithm, run) cell: curve, metrics, timing
    posteriors/<alg>__run<r>__<name>.nc   ArviZ InferenceData of that cell, as NetCDF
    curves.csv               tidy: experiment,algorithm,run,x,value
    summary.json             config, versions, commit, timings, per-x mean, IQM and its 95% interval
    curves.png               learning curves

A cell's JSON is written last and atomically (temporary file, fsync, rename), so a run
killed at any moment leaves either a whole cell or none; a resumed run skips whole cells.
"""

from __future__ import annotations

import json
import math
import platform
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from bayesrl.errors import ConfigError
from bayesrl.experiments.base import CellResult, Experiment
from bayesrl.reports.statistics import INTERVAL_METHOD, point_statistics
from bayesrl.utils import atomic_path, atomic_write

MANIFEST = "manifest.json"
PACKAGES = (
    "bayesrl", "numpy", "scipy", "pymc", "pytensor", "arviz", "torch", "gpytorch", "botorch",
    "gymnasium", "cma", "stable-baselines3", "ray",
)  # fmt: skip


def _json_ready(value: Any) -> Any:
    """Replace non-finite floats (not JSON) by None, recursively; numpy scalars by Python."""
    if isinstance(value, Mapping):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dump_json(path: Path, data: Any) -> None:
    atomic_write(path, (json.dumps(_json_ready(data), indent=2, allow_nan=False) + "\n").encode())


def cell_name(algorithm: str, run: int) -> str:
    return f"{algorithm}__run{run:03d}"


@dataclass(frozen=True)
class StoredCell:
    """A finished cell as read back from ``cells/``."""

    algorithm: str
    run: int
    rows: list[tuple[float, float]]
    metrics: dict[str, Any]
    wall_time: float
    posteriors: list[str]


class ResultsStore:
    """Reads and writes one results directory for one (experiment, config, seed)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.cells_dir = self.root / "cells"
        self.posteriors_dir = self.root / "posteriors"

    # -- manifest ---------------------------------------------------------------------
    def check_compatible(self, manifest: Mapping[str, Any]) -> None:
        """Raise :class:`ConfigError` if the directory holds results of another config.

        Compares without writing anything, so a refused run leaves the directory as it was.
        """
        path = self.root / MANIFEST
        if not path.exists():
            if self.cells_dir.exists() and any(self.cells_dir.iterdir()):
                raise ConfigError(
                    f"--out {self.root} holds cells but no {MANIFEST}; use another --out"
                )
            return
        stored = json.loads(path.read_text())
        wanted = _json_ready(manifest)
        for key in ("experiment", "seed"):
            if stored.get(key) != wanted.get(key):
                raise ConfigError(
                    f"--out {self.root} holds results of {key}={stored.get(key)!r}, "
                    f"not {wanted.get(key)!r}; use another --out"
                )
        diff = _first_difference(stored.get("config", {}), wanted.get("config", {}))
        if diff is not None:
            key, old, new = diff
            raise ConfigError(
                f"--out {self.root} holds results of a different config: {key}={old!r} there, "
                f"{new!r} now; use another --out"
            )

    def write_manifest(self, manifest: Mapping[str, Any]) -> None:
        if not (self.root / MANIFEST).exists():
            dump_json(self.root / MANIFEST, manifest)

    def manifest(self) -> dict[str, Any]:
        path = self.root / MANIFEST
        if not path.exists():
            raise ConfigError(f"{self.root} is not a results directory (no {MANIFEST})")
        return dict(json.loads(path.read_text()))

    # -- cells ------------------------------------------------------------------------
    def has_cell(self, algorithm: str, run: int) -> bool:
        return (self.cells_dir / f"{cell_name(algorithm, run)}.json").exists()

    def write_cell(self, algorithm: str, run: int, result: CellResult, wall_time: float) -> None:
        """Store the cell's posteriors, then (last, atomically) its JSON."""
        name = cell_name(algorithm, run)
        posterior_files = []
        for key, idata in sorted(result.posteriors.items()):
            path = self.posteriors_dir / f"{name}__{key}.nc"
            with atomic_path(path) as tmp:
                idata.to_netcdf(tmp)
            posterior_files.append(str(path.relative_to(self.root)))
        record = {
            "algorithm": algorithm,
            "run": run,
            "rows": [[float(x), float(v)] for x, v in result.rows],
            "metrics": dict(result.metrics),
            "wall_time": wall_time,
            "posteriors": posterior_files,
        }
        dump_json(self.cells_dir / f"{name}.json", record)

    def cells(self) -> list[StoredCell]:
        """All finished cells, sorted by algorithm then run."""
        out = []
        for path in sorted(self.cells_dir.glob("*.json")) if self.cells_dir.exists() else []:
            data = json.loads(path.read_text())
            out.append(
                StoredCell(
                    algorithm=data["algorithm"],
                    run=int(data["run"]),
                    rows=[(float(x), float(v)) for x, v in data["rows"]],
                    metrics=data["metrics"],
                    wall_time=float(data["wall_time"]),
                    posteriors=list(data["posteriors"]),
                )
            )
        return out

    # -- derived outputs --------------------------------------------------------------
    def write_curves_csv(self, experiment: str, cells: Sequence[StoredCell]) -> Path:
        lines = ["experiment,algorithm,run,x,value"]
        for cell in cells:
            lines += [f"{experiment},{cell.algorithm},{cell.run},{x!r},{v!r}" for x, v in cell.rows]
        path = self.root / "curves.csv"
        atomic_write(path, ("\n".join(lines) + "\n").encode())
        return path

    def write_summary(
        self,
        experiment: Experiment,
        config: Any,
        cells: Sequence[StoredCell],
        headline: Mapping[str, Any],
    ) -> dict[str, Any]:
        manifest = self.manifest()
        by_alg = group_by_algorithm(cells)
        summary = {
            "experiment": experiment.name,
            "config": manifest["config"],
            "seed": manifest["seed"],
            "x_label": experiment.x_label,
            "value_label": experiment.value_label,
            "value_definition": experiment.value_definition,
            "versions": package_versions(),
            "python": platform.python_version(),
            "git_commit": git_commit(),
            "wall_time_per_cell": {
                f"{c.algorithm}/run{c.run}": round(c.wall_time, 3) for c in cells
            },
            "algorithms": {alg: curve_statistics(group) for alg, group in by_alg.items()},
            "per_run_metrics": {
                alg: {f"run{c.run}": c.metrics for c in group} for alg, group in by_alg.items()
            },
            "headline": dict(headline),
        }
        dump_json(self.root / "summary.json", summary)
        return summary


def group_by_algorithm(cells: Iterable[StoredCell]) -> dict[str, list[StoredCell]]:
    groups: dict[str, list[StoredCell]] = {}
    for cell in cells:
        groups.setdefault(cell.algorithm, []).append(cell)
    return groups


def curve_statistics(cells: Sequence[StoredCell]) -> dict[str, Any]:
    """Per x across runs: number of runs, mean, interquartile mean and the IQM's
    stratified-bootstrap 95% interval (:mod:`bayesrl.reports.statistics`)."""
    by_x: dict[float, list[float]] = {}
    for cell in cells:
        for x, v in cell.rows:
            by_x.setdefault(x, []).append(v)
    points = [{"x": x, **point_statistics(by_x[x])} for x in sorted(by_x)]
    return {"runs": sorted(c.run for c in cells), "interval": INTERVAL_METHOD, "curve": points}


def package_versions() -> dict[str, str | None]:
    versions: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def git_commit() -> str | None:
    """The commit of the bayesrl source tree, when it is a git checkout."""
    source = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(source), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def _first_difference(old: Any, new: Any, prefix: str = "") -> tuple[str, Any, Any] | None:
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        for key in sorted(set(old) | set(new)):
            diff = _first_difference(old.get(key), new.get(key), f"{prefix}{key}.")
            if diff is not None:
                return diff
        return None
    return None if old == new else (prefix.rstrip("."), old, new)
