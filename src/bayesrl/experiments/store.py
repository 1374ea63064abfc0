"""The results directory: one atomic file per finished cell, everything else rebuilt from them.

Layout of ``OUT/``::

    manifest.json            experiment, config, seed and their fingerprint
    .lock                    held (``flock``) by the run writing into the directory
    cells/<alg>__run<r>.json one per finished (algorithm, run) cell: curve, metrics, timing
    cells/damaged/           cells that could not be counted, moved aside (never deleted)
    posteriors/<alg>__run<r>__<name>.nc   ArviZ InferenceData of that cell, as NetCDF
    partial/<alg>__run<r>.pkl             a resumable cell's progress until it is stored
    curves.csv               tidy: experiment,algorithm,run,x,value
    summary.json             config, versions, commit, timings, per-x mean, IQM and its 95% interval
    curves.png               learning curves

Every file is written atomically (temporary file in the same directory, fsync, rename) with
the permissions the user's umask gives, so a run killed at any moment leaves whole files
only; a cell's JSON is written last, so a resumed run skips whole cells.

One run at a time: :meth:`ResultsStore.locked` takes an exclusive ``flock`` on ``.lock`` for
the whole run, and a second run into the same directory is refused, naming the holder.

Cells are identified by their content — (algorithm, run, fingerprint) — not their file
name. The fingerprint is a hash of the canonical JSON of (experiment, seed, config) the cell
was computed under; a cell whose fingerprint is not the manifest's is never counted, nor a
second cell of the same (algorithm, run). Unreadable cells (truncated, empty, not JSON,
not a cell) are reported with their file name; a run moves them and foreign cells to
``cells/damaged/`` and recomputes them. Directories written before fingerprints existed
(no ``fingerprint`` in the manifest) count their cells without one.

JSON has no inf or NaN: non-finite floats are stored as the strings ``"inf"``, ``"-inf"``
and ``"nan"`` (:func:`bayesrl.utils.encode_json`) and read back as floats.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import math
import os
import platform
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from bayesrl.errors import ConfigError, DamagedFileError, ResultsLocked, ResultsWarning
from bayesrl.experiments.base import CellResult, Experiment
from bayesrl.reports.statistics import INTERVAL_METHOD, point_statistics
from bayesrl.utils import atomic_path, atomic_write, decode_json, dumps_json, read_json

MANIFEST = "manifest.json"
LOCK = ".lock"
DAMAGED = "damaged"
PARTIAL = "partial"
PACKAGES = (
    "bayesrl", "numpy", "scipy", "pymc", "pytensor", "arviz", "torch", "gpytorch", "botorch",
    "gymnasium", "cma", "stable-baselines3", "ray",
)  # fmt: skip


def dump_json(path: Path, data: Any) -> None:
    """Write ``data`` as strict JSON to ``path`` atomically (non-finite floats as strings)."""
    atomic_write(path, (dumps_json(data) + "\n").encode())


def cell_name(algorithm: str, run: int) -> str:
    return f"{algorithm}__run{run:03d}"


def partial_path(partial_dir: Path | str, algorithm: str, run: int) -> Path:
    """The save of a resumable cell in ``OUT/partial/``."""
    return Path(partial_dir) / f"{cell_name(algorithm, run)}.pkl"


def fingerprint(manifest: Mapping[str, Any]) -> str:
    """A stable hash of the canonical JSON (sorted keys, no spaces, non-finite floats as
    strings) of a manifest's experiment, seed and config: 16 hex digits of SHA-256."""
    record = {key: manifest.get(key) for key in ("experiment", "seed", "config")}
    return hashlib.sha256(dumps_json(record, indent=None).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class StoredCell:
    """A finished cell as read back from ``cells/``."""

    algorithm: str
    run: int
    rows: list[tuple[float, float]]
    metrics: dict[str, Any]
    wall_time: float
    posteriors: list[str]
    fingerprint: str | None = None
    path: Path | None = None
    code: str | None = None


def _number(value: Any) -> float:
    """A stored number: a JSON number, a non-finite float's string, or (older files) null
    for a non-finite float."""
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"expected a number, got {value!r}")
    return float(value)


@functools.cache
def code_version() -> str:
    """The code a cell was computed with: bayesrl's version and, for a source checkout, its
    commit (``git describe --always --abbrev=12``), with ``-dirty`` when the package's own
    files (the ``bayesrl`` directory) differ from that commit (:func:`describe_package`).

    A results directory grows over several sessions while the code moves on; the fingerprint
    says the config is the same, this says which code made each cell. Read once per process:
    :func:`~bayesrl.experiments.runner.run_experiment` reads it before its first cell, so a
    commit made while a long run goes on is not credited with that run's cells.
    """
    from bayesrl import __file__ as package_init
    from bayesrl import __version__

    described = describe_package(Path(package_init).resolve().parent)
    return f"{__version__} ({described})" if described else __version__


def describe_package(package: Path) -> str | None:
    """The commit of the checkout holding ``package`` (a directory), with ``-dirty`` if a
    file under ``package`` is modified or untracked; None outside a checkout.

    What ``git describe --dirty`` gives, restricted to the package: that flag looks at the
    whole tree, so a run whose results directory sits in the checkout (``results/``, which
    it modifies as it goes) would mark its own cells dirty although the code was committed.
    """
    described = _git("describe", "--always", "--abbrev=12", cwd=package)
    if described is None:
        return None
    changed = _git("status", "--porcelain", "--untracked-files=normal", "--", ".", cwd=package)
    return f"{described}-dirty" if changed else described


def parse_cell(data: Any, path: Path) -> StoredCell:
    """A cell record read from ``path``; :class:`DamagedFileError` naming the file if it is
    not one."""
    if not isinstance(data, dict):
        raise DamagedFileError(f"{path} is not a cell: expected a JSON object")
    missing = [k for k in ("algorithm", "run", "rows", "metrics", "wall_time") if k not in data]
    if missing:
        raise DamagedFileError(f"{path} is not a cell: no {', '.join(missing)}")
    try:
        algorithm, run = data["algorithm"], data["run"]
        if not isinstance(algorithm, str) or not algorithm:
            raise TypeError(f"algorithm {algorithm!r}")
        if isinstance(run, bool) or not isinstance(run, int) or run < 0:
            raise TypeError(f"run {run!r}")
        rows = [(_number(x), _number(v)) for x, v in decode_json(data["rows"])]
        metrics = decode_json(data["metrics"])
        if not isinstance(metrics, dict):
            raise TypeError("metrics is not an object")
        posteriors = [str(p) for p in data.get("posteriors", [])]
        print_ = data.get("fingerprint")
        if print_ is not None and not isinstance(print_, str):
            raise TypeError(f"fingerprint {print_!r}")
        return StoredCell(
            algorithm=algorithm,
            run=run,
            rows=rows,
            metrics=metrics,
            wall_time=_number(decode_json(data["wall_time"])),
            posteriors=posteriors,
            fingerprint=print_,
            path=path,
            code=str(data["code"]) if data.get("code") is not None else None,
        )
    except (TypeError, ValueError) as err:
        raise DamagedFileError(f"{path} is not a cell: {err}") from None


class ResultsStore:
    """Reads and writes one results directory for one (experiment, config, seed)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.cells_dir = self.root / "cells"
        self.posteriors_dir = self.root / "posteriors"
        self.damaged_dir = self.cells_dir / DAMAGED
        self.partial_dir = self.root / PARTIAL

    def partial_path(self, algorithm: str, run: int) -> Path:
        """Where a resumable cell keeps its progress until it is stored
        (:class:`~bayesrl.experiments.base.CellState`)."""
        return partial_path(self.partial_dir, algorithm, run)

    def begun_cells(self) -> list[tuple[str, int]]:
        """(algorithm, run) of the cells saved in ``partial/`` and not stored yet."""
        begun = []
        for path in sorted(self.partial_dir.glob("*__run*.pkl")):
            algorithm, _, run = path.stem.rpartition("__run")
            if run.isdigit() and not (self.cells_dir / f"{path.stem}.json").exists():
                begun.append((algorithm, int(run)))
        return begun

    # -- the directory itself ---------------------------------------------------------
    def check_usable(self) -> None:
        """Raise :class:`ConfigError` unless ``root`` can become or is our results directory.

        Refused: a path that is not a directory, a directory we cannot write, and a
        directory holding other files (not ours: no manifest) — whose ``curves.csv`` or
        ``summary.json`` a run would otherwise overwrite. Writes nothing.
        """
        root = self.root
        if root.exists():
            if not root.is_dir():
                raise ConfigError(f"--out {root} is not a directory")
            try:
                names = sorted(p.name for p in root.iterdir())
            except OSError as err:
                raise ConfigError(f"--out {root} cannot be read: {err.strerror}") from None
            foreign = [n for n in names if n not in (MANIFEST, LOCK) and not n.startswith(".")]
            if MANIFEST not in names and foreign:
                shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
                raise ConfigError(
                    f"--out {root} is a directory with other files ({shown}) and no "
                    f"{MANIFEST}: not a bayesrl results directory; use an empty or new one"
                )
            target = root
        else:
            target = root.parent
            while not target.exists() and target != target.parent:
                target = target.parent
            if not target.is_dir():
                raise ConfigError(f"--out {root} cannot be created: {target} is not a directory")
        if not os.access(target, os.W_OK | os.X_OK):
            raise ConfigError(f"--out {root} cannot be written: {target} is not writable")

    @contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the directory's exclusive lock (``flock`` on ``.lock``) for the block.

        Raises:
            ResultsLocked: another process holds it; the message names that process.
        """
        path = self.root / LOCK
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as err:
            raise ConfigError(f"--out {self.root} cannot be created: {err.strerror}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                self._refuse_unless_freed(fd)
            since = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
            command = " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))
            holder = f"pid {os.getpid()} on {socket.gethostname()} since {since}: {command}"
            os.ftruncate(fd, 0)
            os.pwrite(fd, holder.encode()[:4000], 0)
            try:
                yield
            finally:
                os.ftruncate(fd, 0)
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def _refuse_unless_freed(self, fd: int) -> None:
        """Raise :class:`ResultsLocked` naming the holder of the lock on ``fd``, unless the
        lock is freed while the holder's name is awaited (then it is ours)."""
        # The holder writes who it is right after it takes the lock, and clears it just
        # before it lets go: wait a moment for either.
        holder = ""
        for _ in range(200):
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip()
            if holder:
                break
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                time.sleep(0.01)
        raise ResultsLocked(
            f"--out {self.root} is in use by another run "
            f"({holder or 'holder unknown'}); wait for it to finish or use another "
            "--out"
        )

    # -- manifest ---------------------------------------------------------------------
    def check_compatible(
        self, manifest: Mapping[str, Any], added_keys: Mapping[str, Any] | None = None
    ) -> None:
        """Raise :class:`ConfigError` if the directory holds results of another config.

        ``added_keys`` maps config keys (dotted) added to the code after the directory was
        written to the value that reproduces the code before them: a stored config that
        lacks such a key is read as holding that value, so the directory continues (its
        manifest and fingerprint unchanged) under a config that sets it so, and only so.
        Compares without writing anything, so a refused run leaves the directory as it was.
        """
        path = self.root / MANIFEST
        if not path.exists():
            if self.cells_dir.exists() and any(self.cells_dir.iterdir()):
                raise ConfigError(
                    f"--out {self.root} holds cells but no {MANIFEST}; use another --out"
                )
            return
        stored = self.manifest()
        wanted = json.loads(dumps_json(manifest))
        for key in ("experiment", "seed"):
            if stored.get(key) != wanted.get(key):
                raise ConfigError(
                    f"--out {self.root} holds results of {key}={stored.get(key)!r}, "
                    f"not {wanted.get(key)!r}; use another --out"
                )
        stored_config = with_added_keys(stored.get("config", {}), added_keys or {})
        diff = _first_difference(stored_config, wanted.get("config", {}))
        if diff is not None:
            key, old, new = diff
            raise ConfigError(
                f"--out {self.root} holds results of a different config: {key}={old!r} there, "
                f"{new!r} now; use another --out"
            )

    def write_manifest(self, manifest: Mapping[str, Any]) -> None:
        if not (self.root / MANIFEST).exists():
            dump_json(self.root / MANIFEST, {**manifest, "fingerprint": fingerprint(manifest)})

    def manifest(self) -> dict[str, Any]:
        """The manifest as stored (non-finite floats still as strings)."""
        path = self.root / MANIFEST
        if not path.exists():
            raise ConfigError(f"{self.root} is not a results directory (no {MANIFEST})")
        data = read_json(path, DamagedFileError)
        if not isinstance(data, dict) or "experiment" not in data or "config" not in data:
            raise DamagedFileError(f"{path} is not a bayesrl manifest")
        return dict(data)

    def fingerprint(self) -> str:
        """The fingerprint of the directory's config: the manifest's, or for a directory
        written before fingerprints existed, the hash of its manifest as stored."""
        manifest = self.manifest()
        return str(manifest.get("fingerprint") or fingerprint(manifest))

    # -- cells ------------------------------------------------------------------------
    def write_cell(
        self,
        algorithm: str,
        run: int,
        result: CellResult,
        wall_time: float,
        fingerprint: str | None = None,
    ) -> None:
        """Store the cell's posteriors, then (last, atomically) its JSON.

        ``fingerprint`` (default: the manifest's) labels the config it was computed under.
        """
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
            "fingerprint": fingerprint or self.fingerprint(),
            "rows": [[float(x), float(v)] for x, v in result.rows],
            "metrics": dict(result.metrics),
            "wall_time": wall_time,
            "posteriors": posterior_files,
            "code": code_version(),
        }
        dump_json(self.cells_dir / f"{name}.json", record)

    def cells(self, repair: bool = False) -> list[StoredCell]:
        """The cells that count, sorted by algorithm then run.

        Counted: readable cells whose fingerprint is the manifest's, one per (algorithm,
        run) — the one under its own name if there are several. Every other ``*.json`` in
        ``cells/`` is reported in a :class:`~bayesrl.errors.ResultsWarning` naming the file;
        with ``repair`` (a run, holding the lock) it is moved to ``cells/damaged/`` so that
        its cell is recomputed, and a counted cell under another name is renamed to its own.
        """
        if not self.cells_dir.exists():
            return []
        manifest = self.manifest()
        expected = self.fingerprint()
        legacy = "fingerprint" not in manifest
        found: dict[tuple[str, int], StoredCell] = {}
        for path in sorted(self.cells_dir.glob("*.json")):
            try:
                if not path.is_file():
                    raise DamagedFileError(f"{path} is not a file")
                cell = parse_cell(read_json(path, DamagedFileError), path)
            except DamagedFileError as err:
                self._set_aside(path, str(err), repair)
                continue
            if cell.fingerprint != expected and not (legacy and cell.fingerprint is None):
                self._set_aside(
                    path,
                    f"{path} was computed under another config (fingerprint "
                    f"{cell.fingerprint}, not the manifest's {expected})",
                    repair,
                )
                continue
            key = (cell.algorithm, cell.run)
            own = path.name == f"{cell_name(*key)}.json"
            previous = found.get(key)
            if previous is not None:
                keep, drop = (cell, previous) if own else (previous, cell)
                assert drop.path is not None
                self._set_aside(
                    drop.path,
                    f"{drop.path} repeats {cell.algorithm} run {cell.run} of {keep.path}",
                    repair,
                )
                found[key] = keep
                continue
            found[key] = cell
        out = []
        for key, cell in sorted(found.items()):
            own_path = self.cells_dir / f"{cell_name(*key)}.json"
            if repair and cell.path != own_path and not own_path.exists():
                assert cell.path is not None
                os.replace(cell.path, own_path)
                warnings.warn(
                    f"{cell.path} holds {key[0]} run {key[1]}: renamed to {own_path.name}",
                    ResultsWarning,
                    stacklevel=2,
                )
                cell = StoredCell(**{**cell.__dict__, "path": own_path})
            out.append(cell)
        return out

    def _set_aside(self, path: Path, reason: str, repair: bool) -> None:
        if not repair:
            warnings.warn(f"{reason}; not counted", ResultsWarning, stacklevel=3)
            return
        self.damaged_dir.mkdir(parents=True, exist_ok=True)
        target = self.damaged_dir / path.name
        n = 0
        while target.exists():
            n += 1
            target = self.damaged_dir / f"{path.name}.{n}"
        os.replace(path, target)
        warnings.warn(f"{reason}; moved to {target} and not counted", ResultsWarning, stacklevel=3)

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
            "fingerprint": self.fingerprint(),
            "x_label": experiment.x_label,
            "value_label": experiment.value_label,
            "value_definition": experiment.value_definition,
            "versions": package_versions(),
            "python": platform.python_version(),
            "git_commit": git_commit(),
            "code_per_cell": {f"{c.algorithm}/run{c.run}": c.code for c in cells},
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
    return _git("rev-parse", "HEAD")


def _git(*args: str, cwd: Path | None = None) -> str | None:
    """``git args`` run in ``cwd`` (default: the bayesrl source tree): its output, or None
    outside a checkout (or when it prints nothing)."""
    source = cwd if cwd is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(source), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def with_added_keys(config: Any, added: Mapping[str, Any]) -> Any:
    """``config`` with each dotted key of ``added`` it lacks set to its value there (as
    stored JSON: non-finite floats as strings): a stored config read as the code of today
    reads it (:attr:`~bayesrl.experiments.base.Experiment.added_keys`)."""
    if not added or not isinstance(config, Mapping):
        return config
    config = json.loads(json.dumps(config))
    for dotted, value in added.items():
        *parents, last = dotted.split(".")
        node = config
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict) and last not in node:
            node[last] = json.loads(dumps_json(value))
    return config


def _first_difference(old: Any, new: Any, prefix: str = "") -> tuple[str, Any, Any] | None:
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        for key in sorted(set(old) | set(new)):
            diff = _first_difference(old.get(key), new.get(key), f"{prefix}{key}.")
            if diff is not None:
                return diff
        return None
    if old is None and new == "nan":  # written before non-finite floats were kept: NaN
        return None
    return None if old == new else (prefix.rstrip("."), old, new)
